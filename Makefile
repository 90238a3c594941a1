# BiliVLA Deploy. `make demo` and `make test` work on a fresh machine: they create .venv and
# install what the project needs (idempotent: the second run only checks a stamp).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-dev

.PHONY: setup demo test test-slow lint bench bench-learning eval-check soak proto clean images images-check lock \
	lock-check deploy-check

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)
	@scripts/install-prometheus.sh
	@scripts/install-browser.sh
	@scripts/install-tokenizers.sh

## The closed loop on the simulated phantom: router, model server and edge agent on loopback.
demo: setup
	$(VENV)/bin/bilivla demo

## The whole test suite (unit, integration on loopback Zenoh and virtual CAN, the demo itself).
test: setup
	HF_HUB_OFFLINE=1 $(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy protos services apps edge_agent model_server sim bench evaluation training
	$(VENV)/bin/hadolint deploy/edge.Dockerfile deploy/server.Dockerfile

## Container images: lint both Dockerfiles, resolve their deps, build the edge image and run its entry point.
images: setup
	$(PY) scripts/build-images

images-check: setup
	$(PY) scripts/build-images --check-only

## The images' Python dependencies, locked with hashes (deploy/requirements/*.txt) from pyproject.toml.
lock: setup
	scripts/lock-requirements

## The committed locks are what scripts/lock-requirements makes today (needs PyPI).
lock-check: setup
	$(PY) -m pytest -q tests/test_image_locks.py -k the_lock_is_what_the_script_makes

## docs/deploy.md's runbook on two hosts: network namespaces cart and gpu running what deploy/*/compose.yaml
## run (root; ~2 min; not part of make test). Logs of the last runs in artifacts/deploy-check/.
deploy-check: setup
	@scripts/install-alertmanager.sh
	HF_HUB_OFFLINE=1 $(PY) -m pytest -q -s -m deploy tests/deploy

## Latency benchmarks against their targets; prints numbers and writes artifacts/bench/*.json.
## SOAK_S: the 30 Hz soak's stepping time (the issue's target: 600 s on an otherwise idle machine).
SOAK_S ?= 600
bench: setup
	$(PY) bench/loop_latency.py --out artifacts/bench/loop_latency.json
	$(PY) bench/request_paths.py --out artifacts/bench/request_paths.json
	$(PY) bench/edge_soak.py --duration $(SOAK_S) --out artifacts/bench/edge_soak.json
	$(PY) bench/decision_signing.py --out artifacts/bench/decision_signing.json
	$(PY) bench/sim_observe.py --out artifacts/bench/sim_observe.json
	$(PY) bench/throughput.py --out artifacts/bench/throughput.json
	$(PY) bench/pool_throughput.py --out artifacts/bench/pool_throughput.json
	$(PY) bench/decode_efficiency.py --out artifacts/bench/decode_efficiency.json
	$(PY) bench/grammar_mask.py --out artifacts/bench/grammar_mask.json
	$(MAKE) bench-learning
	$(PY) bench/console_estop.py --out artifacts/bench/console_estop.json
	$(PY) bench/recorder_fsync.py --out artifacts/bench/recorder_fsync.json
	$(PY) bench/drive_safety.py --out artifacts/bench/drive_safety.json

## False trips of the drives' heartbeat watch with no fault injected (docs/deploy.md); MINUTES=30 by default.
MINUTES ?= 30
soak: setup
	$(PY) bench/heartbeat_soak.py --minutes $(MINUTES) --out artifacts/bench/heartbeat_soak.json

## Does training learn? SFT then GRPO of a somewhat larger tiny Qwen3-VL for about an hour on the CPU
## (PR / mIoU on the held-out split, the GRPO temperature probe, each reward term's gain), then SR of
## both through bilivla eval (3 trials a task; Table 1 used --closed-loop-trials 11).
bench-learning: setup
	$(PY) -m bench.train_learning --work artifacts/learning --out artifacts/bench/train_learning.json

## The evaluation's measurement (docs/evaluation.md): reference, oracle, always-forward and majority on
## the default phantom, 11 trials x 50 steps at 2 Hz, a new anatomy per trial, on a seed no test uses,
## with the limits relaxed for a loaded host as measured there (about an hour).
EVAL_LIMITS := --deadline 0.45 --infra-retries 2 --edge-set camera.max_frame_age_s=1.0 --edge-set can.heartbeat_period_s=0.3 \
	--edge-set camera.first_frame_timeout_s=40
eval-check: setup
	$(VENV)/bin/bilivla data generate artifacts/eval-data --frames 1000 --workers 2 --overwrite
	$(VENV)/bin/bilivla eval --backend reference --dataset artifacts/eval-data --seed 3117 $(EVAL_LIMITS) --out artifacts/eval-check

## Regenerate the protobuf code (committed; tests/test_protos.py checks it is current).
proto: setup
	$(PY) -m grpc_tools.protoc -I. --python_out=. --pyi_out=. protos/bilivla/v1/bilivla.proto

clean:
	rm -rf $(VENV) artifacts .pytest_cache .mypy_cache .ruff_cache *.egg-info
