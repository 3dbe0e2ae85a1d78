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

.PHONY: venv demo test bench lock render ingest train train-long eval eval-zeroshot clean-cache serve serve-stop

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

# Students on the default synthetic caches (after `make demo` made them): every ablation variant, demo schedule.
train: $(STAMP)
	$(FR3D) train-student --variants all --schedule demo
# About 10x longer (FR3D only); evaluate it with `$(FR3D) evaluate --schedule long`.
train-long: $(STAMP)
	$(FR3D) train-student --variants A6 --schedule long

eval: $(STAMP)
	$(FR3D) evaluate --splits val --tag val

eval-zeroshot: $(STAMP)
	$(FR3D) evaluate --splits zs-wide zs-12hz --tag zeroshot --no-runtime

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

bench: $(STAMP)
	$(BIN)/python bench/render.py
	$(BIN)/python bench/extract.py
	$(BIN)/python bench/train.py
	$(BIN)/python bench/rollout.py

# Re-resolve the pinned versions from the current environment.
lock: $(STAMP)
	{ echo "# Resolved versions that CI tested (pip constraints file; regenerate with 'make lock')."; \
	  $(BIN)/pip freeze --exclude-editable | sed 's/^torch==\(.*\)+cpu/torch==\1/'; } > requirements.lock

clean-cache:
	rm -rf $(FR3D_CACHE)

# Local Prefect server (127.0.0.1, SQLite under .prefect/, no UI, no telemetry) serving the stage deployments.
PREFECT_PORT ?= 4200
serve: $(STAMP)
	mkdir -p $(PREFECT_HOME)
	PREFECT_HOME=$(PREFECT_HOME) $(BIN)/prefect server start --host 127.0.0.1 --port $(PREFECT_PORT) --no-ui \
	  > $(PREFECT_HOME)/server.log 2>&1 & echo $$! > $(PREFECT_HOME)/server.pid
	for i in $$(seq 60); do curl -sf http://127.0.0.1:$(PREFECT_PORT)/api/health >/dev/null && break; sleep 1; done
	PREFECT_API_URL=http://127.0.0.1:$(PREFECT_PORT)/api PREFECT_RUNNER_POLL_FREQUENCY=2 \
	  $(BIN)/python -m flows.serve > $(PREFECT_HOME)/serve.log 2>&1 & echo $$! > $(PREFECT_HOME)/serve.pid
	@echo "Prefect API on http://127.0.0.1:$(PREFECT_PORT)/api; deployments served (logs in $(PREFECT_HOME))."
	@echo "export PREFECT_API_URL=http://127.0.0.1:$(PREFECT_PORT)/api, then e.g.:"
	@echo "  prefect deployment run 'extract-tokens/default' --param split=val --watch"

serve-stop:
	-test -f $(PREFECT_HOME)/serve.pid && kill $$(cat $(PREFECT_HOME)/serve.pid); rm -f $(PREFECT_HOME)/serve.pid
	-test -f $(PREFECT_HOME)/server.pid && kill $$(cat $(PREFECT_HOME)/server.pid); rm -f $(PREFECT_HOME)/server.pid
