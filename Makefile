# StereoUrban: `make stages` builds the sample dataset, `make test` runs the tests,
# `make bench` writes benchmarks/report.json.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray
MANIFEST ?= manifests/sample.csv
WORKSPACE ?= data/sample
CONFIG ?= pipelines/sample.toml
SAMPLE_DIR ?= data/sample-source
JOBS ?= 2

.PHONY: install stages sample corpus test bench docs clean lock

$(STAMP): pyproject.toml requirements.lock
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c requirements.lock -e '.[dev,bench]'
	touch $(STAMP)

install: $(STAMP)

# the tests also cover the Ray executor and `stereourban view` (Rerun): the optional extras, on top
# of the default install
$(RAY_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -c requirements.lock -e '.[dev,bench,ray,view]'
	touch $(RAY_STAMP)

# The embedded sample: synthetic VR180 clips with ground truth, rendered once (cached).
sample: $(STAMP)
	$(BIN)/stereourban sample --out $(SAMPLE_DIR) --manifest manifests/sample.csv --jobs $(JOBS)

stages: $(STAMP)
	@if [ "$(MANIFEST)" = "manifests/sample.csv" ]; then $(MAKE) --no-print-directory sample; fi
	$(BIN)/stereourban run --manifest $(MANIFEST) --workspace $(WORKSPACE) --config $(CONFIG) --jobs $(JOBS)
	$(BIN)/stereourban inspect --workspace $(WORKSPACE)

# The synthetic training corpus (docs/policy.md, "Training corpus"): 18 walks rendered once (cached in
# data/corpus-source), built like any footage into data/corpus; its shards: data/corpus/shards.
corpus: $(STAMP)
	$(BIN)/stereourban corpus --out data/corpus-source --manifest manifests/corpus.csv --jobs $(JOBS)
	$(BIN)/stereourban run --manifest manifests/corpus.csv --workspace data/corpus --config pipelines/corpus.toml --jobs $(JOBS)
	$(BIN)/stereourban inspect --workspace data/corpus --shards data/corpus/shards

# lerobot reads our LeRobot export in the tests. Its releases pin torch<2.11 (a multi-GB CUDA build
# here), so it goes in without its dependencies beside torch 2.13 (CPU); what its dataset code
# imports comes with the dev extra (datasets, accelerate). docs/formats/release.md.
LEROBOT_STAMP := $(VENV)/.installed-lerobot
$(LEROBOT_STAMP): $(RAY_STAMP)
	$(BIN)/python -m pip install -q --no-deps -c requirements.lock lerobot==0.4.4
	touch $(LEROBOT_STAMP)

# the report's browser test drives Debian's Chromium through Playwright (docs/report.md); it is
# installed when missing and this can (root and apt-get), else that test is skipped with the reason
BROWSER_STAMP := $(VENV)/.installed-chromium
$(BROWSER_STAMP): $(STAMP)
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium >/dev/null 2>&1; }; }; } || \
	  echo "chromium not installed: the report's browser test will be skipped"
	touch $(BROWSER_STAMP)

# the documentation site (README "Documentation"): the generated reference pages, then MkDocs with
# warnings as errors into build/site (the suite builds it too: tests/test_docs.py)
docs: $(STAMP)
	$(BIN)/python docs/generate.py
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

test: $(RAY_STAMP) $(LEROBOT_STAMP) $(BROWSER_STAMP)
	$(BIN)/python -m pytest -q tests

# `make bench ONLY=rectify,odometry` re-runs those sections and keeps the rest of the report
bench: $(STAMP)
	$(BIN)/python -m benchmarks.run --out benchmarks/report.json $(if $(ONLY),--only $(ONLY))

# Re-pin the whole dependency tree from the current environment.
lock: $(STAMP)
	$(BIN)/python -m pip freeze --exclude-editable | grep -v '^-e' > requirements.lock

clean:
	rm -rf $(VENV) data build *.egg-info
