"""Read a LeRobot export with lerobot's own LeRobotDataset (run as a script: a process of its own).

lerobot 0.4 pins torch<2.11 and imports torchvision at the top of its dataset modules; here it is
installed with --no-deps beside torch 2.13 (CPU), where torchvision cannot be imported. Its
dataset code only calls torchvision for image transforms and video decoding, which this reader
does not use: an empty stand-in module is registered when the real one fails to import. The
videos are decoded with PyAV the way LeRobot's lookup does it: the frame whose timestamp is within
``tolerance_s`` of from_timestamp + timestamp. Prints one JSON object.
"""

from __future__ import annotations

import importlib.machinery
import json
import os
import sys
import types

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def _torchvision_stand_in() -> None:
    try:
        import torchvision  # noqa: F401
        return
    except Exception:  # noqa: BLE001 - absent, or present and broken beside this torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
    import datasets  # noqa: F401 - decides before the stand-in exists that torchvision is absent

    tv = types.ModuleType("torchvision")
    tv.__spec__ = importlib.machinery.ModuleSpec("torchvision", None)
    tr = types.ModuleType("torchvision.transforms")

    class ToTensor:  # only reached for image features, which the export has none of
        def __call__(self, pic):
            raise RuntimeError("torchvision is not available")

    tr.ToTensor = ToTensor
    tv.transforms = tr
    sys.modules.update({"torchvision": tv, "torchvision.transforms": tr})


def main(root: str, probe: list[int]) -> dict:
    _torchvision_stand_in()
    import av
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/stereourban", root=root)
    out = {"num_frames": ds.num_frames, "num_episodes": ds.num_episodes, "fps": ds.fps,
           "features": {k: list(v["shape"]) for k, v in ds.features.items()},
           "video_keys": list(ds.meta.video_keys), "tolerance_s": ds.tolerance_s, "items": []}
    for idx in probe:
        item = ds.hf_dataset[idx]  # the non-video features, through LeRobot's own transform
        ep = int(item["episode_index"])
        epm = ds.meta.episodes[ep]
        rec = {k: np.asarray(item[k]).tolist() for k in ("observation.state", "observation.pose", "action",
                                                          "timestamp", "episode_index", "source_timestamp_s",
                                                          "source_frame_index", "arrived")}
        key = ds.meta.video_keys[0]
        path = os.path.join(root, ds.meta.get_video_file_path(ep, key))
        query = float(epm[f"videos/{key}/from_timestamp"]) + float(item["timestamp"])
        with av.open(path) as c:
            frames = [(f.time, f.to_ndarray(format="rgb24")) for f in c.decode(c.streams.video[0])]
        t, img = min(frames, key=lambda f: abs(f[0] - query))
        rec["video_time_error_s"] = abs(t - query)
        rec["video_mean"] = float(img.mean())
        rec["video_shape"] = list(img.shape)
        rec["video_pixels"] = img[::40, ::40].astype(int).tolist()
        out["items"].append(rec)
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], [int(x) for x in sys.argv[2:]])))
