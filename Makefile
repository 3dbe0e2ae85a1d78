# fr3d front door. Every target creates/uses the project's own virtual environment (.venv).
PY        ?= python3
VENV      ?= .venv
BIN       := $(VENV)/bin
STAMP     := $(VENV)/.installed
FR3D      := $(BIN)/fr3d
export FR3D_DATA  ?= $(CURDIR)/data
export FR3D_CACHE ?= $(CURDIR)/cache
# Local, quiet Prefect: state under .prefect/, no telemetry, no UI.
export PREFECT_HOME ?= $(CURDIR)/.prefect
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1
export PREFECT_SERVER_UI_ENABLED := false
export PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW := ignore
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS ?= 90

.PHONY: venv demo test bench lock render ingest clean-cache

venv: $(STAMP)

# torch first and exactly: the local CPU wheel; a looser spec pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -c requirements.lock -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(FR3D) demo

render: $(STAMP)
	$(FR3D) render

ingest: $(STAMP)
	$(FR3D) ingest --dataset synthetic

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

bench: $(STAMP)
	$(BIN)/python bench/render.py

# Re-resolve the pinned versions from the current environment.
lock: $(STAMP)
	{ echo "# Resolved versions that CI tested (pip constraints file; regenerate with 'make lock')."; \
	  $(BIN)/pip freeze --exclude-editable | sed 's/^torch==\(.*\)+cpu/torch==\1/'; } > requirements.lock

clean-cache:
	rm -rf $(FR3D_CACHE)
