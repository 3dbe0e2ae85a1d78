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

.PHONY: venv demo test smoke lint bench lock render ingest train train-long teacher-data teacher-pairs teacher-curriculum ship-teacher eval eval-zeroshot reproduce clean-cache serve serve-stop

# The torch that CI tests; pyproject.toml allows a range (a user's own CUDA build), the lock pins this one.
TORCH     := 2.13.0

# uv installs the venv (35 s from a cold cache here, against about 3 min for pip). torch first and exactly, the
# CPU build from TORCH_FIND_LINKS: a looser spec pulls a multi-GB CUDA build. uv reads no pip.conf, so pip's
# PIP_FIND_LINKS (where the CPU wheel lies on this project's machines) is passed on; elsewhere PyTorch's CPU index.
UV_VERSION       ?= 0.13.15
TORCH_FIND_LINKS ?= $(or $(PIP_FIND_LINKS),https://download.pytorch.org/whl/cpu/torch/)
UV               := $(BIN)/uv pip
UV_PY             = --python $(BIN)/python

venv: $(STAMP)

$(STAMP): pyproject.toml setup.py requirements.lock
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	test -x $(BIN)/uv || $(BIN)/pip install -q --disable-pip-version-check uv==$(UV_VERSION)
	$(UV) install $(UV_PY) -q torch==$(TORCH)+cpu --find-links $(TORCH_FIND_LINKS)
	$(UV) install $(UV_PY) -q -c requirements.lock -e '.[test,notebook]'
	touch $(STAMP)

demo: $(STAMP)
	$(FR3D) demo

render: $(STAMP)
	$(FR3D) render

ingest: $(STAMP)
	$(FR3D) ingest --dataset synthetic

# Students on the default synthetic caches (after `make demo` made them): every ablation variant, demo schedule.
train: $(STAMP)
	$(FR3D) train-student --variants all --schedule demo --at-once 2
# About 10x longer (FR3D only); evaluate it with `$(FR3D) evaluate --schedule long`.
train-long: $(STAMP)
	$(FR3D) train-student --variants A6 --schedule long

# The shipped students (weights/fr3d-tiny-A{2,6}-full.safetensors and their cards) from the shipped teacher:
# the full world (the default's splits + 224 training sequences), its token stores, both students (seed 0,
# schedule ship), their learning curves, the evaluation and the cards. Resumable; see README for its time.
reproduce: $(STAMP)
	$(FR3D) render --world full
	$(FR3D) ingest --dataset synthetic
	$(FR3D) extract --splits train extra-train val zs-wide zs-12hz
	$(FR3D) ship-students --seed 0

# The teacher's motion curriculum (pipeline/teacher_curriculum.py: pairs, recurrent, joint, readout; hours on 2 cores;
# resumable: rerun the same command). Keep its data and runs outside the work tree, e.g.
#   FR3D_DATA=$$HOME/fr3d-data FR3D_CACHE=$$HOME/fr3d-cache nohup make teacher-curriculum > curriculum.log 2>&1 &
# Flags of a curriculum other than the default (e.g. CURRICULUM_FLAGS='--recurrent-steps 4000'): give ship-teacher
# the same ones, so it finds that curriculum's runs. teacher-pairs: stage 1 alone (the same run as the curriculum's).
CURRICULUM_FLAGS ?=
teacher-data: $(STAMP)
	$(FR3D) render --world teacher-motion --no-progress
	$(FR3D) render --world default --no-progress
	$(FR3D) ingest --dataset synthetic

teacher-pairs: teacher-data
	$(FR3D) train-teacher-pairs --steps 8000 --no-progress

teacher-curriculum: teacher-data
	$(FR3D) train-teacher-curriculum --no-progress $(CURRICULUM_FLAGS)

# After the curriculum: its teacher becomes weights/cut3r-tiny-synthetic.safetensors (card, curves, old and new scores).
ship-teacher: $(STAMP)
	$(FR3D) ship-teacher $(CURRICULUM_FLAGS)

eval: $(STAMP)
	$(FR3D) evaluate --splits val --tag val

eval-zeroshot: $(STAMP)
	$(FR3D) evaluate --zeroshot --tag zeroshot-all --no-runtime

test: lint
	$(BIN)/python -m pytest -q tests

# About 20 s (2 min beside a training run): every module imports, every command's help renders, a one-sequence
# pipeline runs (flows/smoke.py).
smoke: $(STAMP)
	$(BIN)/python -m flows.smoke

# ruff's rule selection and the import contracts (the layers of pipeline/, no cycles) are in pyproject.toml
# ([tool.ruff.lint], [tool.importlinter]); the versions are the lock's.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

bench: $(STAMP)
	$(BIN)/python bench/run.py

bench-full: $(STAMP)
	$(BIN)/python bench/run.py --full

# Resolve requirements.lock from pyproject.toml (dependencies and the test and notebook extras) with uv.
# Versions already in the lock are kept while they still satisfy pyproject.toml; to move them:
#   make lock UPGRADE=--upgrade                      every package to its newest allowed version
#   make lock UPGRADE='--upgrade-package zarr'       one package (repeat the flag for more)
# torch resolves to the CPU build of $(TORCH) (--find-links: pip's, or the PyTorch CPU index), so the lock gets
# none of the CUDA wheels a PyPI torch depends on; it is written as torch==$(TORCH), the Makefile's pin.
# To move torch: change TORCH above, then `make lock`. Takes a few seconds (1.3 s for uv itself, its cache warm).
UPGRADE          ?=
lock: $(STAMP)
	echo "torch==$(TORCH)+cpu" > $(VENV)/torch-cpu.txt
	$(UV) compile pyproject.toml --extra test --extra notebook $(UV_PY) \
	  -c $(VENV)/torch-cpu.txt --find-links $(TORCH_FIND_LINKS) $(UPGRADE) \
	  --no-annotate --no-header --quiet -o requirements.lock
	{ echo "# Versions that CI tests (a pip constraints file), resolved by 'make lock' from pyproject.toml."; \
	  sed 's/^torch==\(.*\)+cpu$$/torch==\1/' requirements.lock; } > requirements.lock.tmp
	mv requirements.lock.tmp requirements.lock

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

# The runner first, and the server only once the runner has exited: on SIGTERM the runner pauses its
# deployments through the API, which takes about 4 s with the server up; with the server already gone it
# retries for a minute or more (80 s measured after one deployment run). A pid is ours when its command line
# is the one `make serve` started (a stale pid file may name another process by now); once signalled it has
# stopped only when it is gone or a zombie with no thread left (ps stat "Z", not "Zl"): an exiting process
# loses its command line before it is a zombie, so the command line alone said "stopped" too early (CI saw it).
SERVE_STOP_WAIT ?= 90
serve-stop:
	@ours() { ps -o args= -p $$1 2>/dev/null | grep -q "$$2"; }; \
	alive() { s=$$(ps -o stat= -p $$1 2>/dev/null) || return 1; case $$s in Z*l*) return 0;; Z*|"") return 1;; esac; }; \
	for p in "serve:flows.serve" "server:server start"; do \
	  name=$${p%%:*}; cmd=$${p#*:}; pidfile=$(PREFECT_HOME)/$$name.pid; \
	  test -f $$pidfile || continue; pid=$$(cat $$pidfile); \
	  if ours $$pid "$$cmd"; then \
	    kill $$pid; \
	    for i in $$(seq $$(( $(SERVE_STOP_WAIT) * 5 ))); do alive $$pid || break; sleep 0.2; done; \
	    if alive $$pid; then \
	      echo "$$name (pid $$pid) is still stopping after $(SERVE_STOP_WAIT) s (log: $(PREFECT_HOME)/$$name.log);" \
	        "run 'make serve-stop' again later"; exit 1; \
	    fi; \
	    echo "$$name (pid $$pid) stopped"; \
	  fi; \
	  rm -f $$pidfile; \
	done
