"""What every command shares: the ``app``, the shared options, ``fail`` (exit 2 with the reason)."""

from __future__ import annotations

import typer

from ..config import ConfigError

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="StereoUrban: Internet VR180 walking videos -> a metric stereo navigation dataset.")

ManifestOpt = typer.Option(None, "--manifest", "-m", help="Source list (CSV or JSONL; default: the workspace's own "
                           "W/manifest.csv from its last run).")
WorkspaceOpt = typer.Option(..., "--workspace", "-w", help="Output folder; re-runs skip finished work.")
ConfigOpt = typer.Option(None, "--config", "-c", help="Pipeline TOML (default: built-in defaults).")
JobsOpt = typer.Option(None, "--jobs", "-j", help="Worker processes (default: executor.jobs of the config).")
ForceOpt = typer.Option(False, "--force", help="Redo finished items.")
ExecutorOpt = typer.Option(None, "--executor", help="local (default) or ray (needs stereourban[ray]).")
AddressOpt = typer.Option(None, "--address", help="Ray cluster: auto, ray://host:10001, or empty for a local Ray.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No progress bars.")
DeviceOpt = typer.Option(None, "--device", help="auto (default: a GPU when there is one), cpu or cuda.")


def fail(msg: str, code: int = 2) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def check_executor(kind: str, what: str) -> None:
    from ..stages.graph import EXECUTORS

    if kind not in EXECUTORS:
        raise ConfigError(f"{what} {kind!r} is not one of: {', '.join(EXECUTORS)}")
