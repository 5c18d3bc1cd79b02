# grip-lightning — `make help` lists every target.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
GRIP := $(VENV)/bin/grip
# The torch build to install first, and the index it comes from. On Linux, PyPI's torch wheel
# is the CUDA build (GBs of NVIDIA libraries): for the CPU build say where it is,
#   make install TORCH_INDEX=https://download.pytorch.org/whl/cpu
# and for a GPU the CUDA index that matches your driver (e.g. .../whl/cu128). Empty (the
# default): pip's own configuration decides. TORCH= (empty) keeps a torch already there.
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
# Raw ApolloScape folder: the shared copy beside the project when present, else data/raw.
RAW ?= $(if $(wildcard ../shared/data/apolloscape/prediction_train),../shared/data/apolloscape,data/raw/apolloscape)
OUT ?= data/processed
CONFIG ?= configs/apolloscape_grip_pp.yaml
RUNS ?= runs
PYTEST_ARGS ?= -n 2
SWEEP ?= sweeps/apolloscape_grip_pp.yaml
SCHEDULE ?= short

# submit-member-NAME: one member of make submit's ensemble (a pattern rule: always run)
.PHONY: help install prepare train submit test lint bench sweep sweep-report ablation dashboard gpu-check clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sort | \
		awk 'BEGIN {FS = ":.*## "}; {printf "  make %-13s %s\n", $$1, $$2}'

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(if $(TORCH),$(VENV)/bin/pip install -q $(if $(TORCH_INDEX),--index-url "$(TORCH_INDEX)") "$(TORCH)")
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed ## create .venv and install the project (+ dev tools)

prepare: install ## ApolloScape raw -> Parquet scenes in $(OUT)/apolloscape (skips if up to date)
	$(GRIP) prepare apolloscape --raw $(RAW) --out $(OUT)

train: prepare ## fit GRIP++ with $(CONFIG), then test the best checkpoint on the held-out split
	$(GRIP) fit --config $(CONFIG) --run.overwrite true --run.test_after_fit true $(ARGS)

# make submit's model: the ensemble of $(CONFIG) and these study overlays on it, each trained
# as configs/submit.yaml says, their forecasts averaged (docs/evaluation.md#make-submit; on
# the folds -2.2 % WSADE against the default alone, 6 pairs, docs/accuracy.md). SUBMIT_MEMBERS=default
# is the one-model recipe. The mirror helps one model and not the ensemble (3 of 4 folds).
SUBMIT_MEMBERS ?= default agent_attention_2 time_attention epochs_70 authors_heading agent_attention_2_epochs_70
SUBMIT_MIRROR ?= $(if $(word 2,$(SUBMIT_MEMBERS)),false,true)
SUBMIT_RUN := $(RUNS)/apolloscape_grip_pp_submit
submit_run = $(SUBMIT_RUN)$(if $(filter default,$(1)),,_$(1))
# make -j2 submit: two members side by side, one thread each (faster on 2 cores than one
# 2-thread run after the other), each logging to $(RUNS)/<its run>.log
PARALLEL = $(filter -j%,$(MAKEFLAGS))
submit: $(addprefix submit-member-,$(SUBMIT_MEMBERS)) ## train the SUBMIT_MEMBERS ensemble on all labelled splits + the test input (fixed epochs); write + check the submission (-j2: two at once)
	$(GRIP) predict $(foreach m,$(SUBMIT_MEMBERS),--ckpt $(call submit_run,$(m))/checkpoints/last.ckpt) \
		--eval_mirror $(SUBMIT_MIRROR) --data $(OUT)/apolloscape --split submit --out $(SUBMIT_RUN)/submission.txt
	@echo "upload $(SUBMIT_RUN)/submission.txt to the ApolloScape trajectory leaderboard"

submit-member-%: prepare
	@mkdir -p $(RUNS)$(if $(PARALLEL),; echo "training $(call submit_run,$*): log in $(call submit_run,$*).log")
	$(if $(PARALLEL),OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 )$(GRIP) fit --config $(CONFIG) \
		$(if $(filter default,$*),,--config configs/study/$*.yaml )--config configs/submit.yaml --data.data_dir $(OUT)/apolloscape \
		--run.dir $(RUNS) --run.name $(notdir $(call submit_run,$*)) --run.overwrite true \
		$(if $(PARALLEL),--trainer.enable_progress_bar false )$(ARGS)$(if $(PARALLEL), > $(call submit_run,$*).log 2>&1)

sweep: prepare ## Optuna sweep $(SWEEP) (resumable; run it in several shells to parallelise)
	$(GRIP) sweep $(SWEEP) $(ARGS)

sweep-report: install ## best trial, importances and plots of $(SWEEP)'s study
	$(GRIP) sweep $(SWEEP) --report --out $(RUNS)/sweep_report $(ARGS)

ablation: prepare ## the paper's ablation B1..B13 over seeds 0,1,2, SCHEDULE=short (7 epochs) or full
	$(GRIP) ablation --schedule $(SCHEDULE) --seeds 0,1,2 --jobs 2 $(ARGS)

test: install ## run the test suite
	$(PY) -m pytest $(PYTEST_ARGS)

dashboard: install ## TensorBoard over $(RUNS) (+ optuna-dashboard: ARGS="--sweep FILE"); prints URLs
	$(GRIP) dashboard --runs $(RUNS) $(ARGS)

lint: install ## ruff
	$(VENV)/bin/ruff check .

bench: install ## speed benchmarks (table; the authors' figures as a stored reference)
	$(GRIP) bench startup prepare train profile infer latency flops models --raw $(RAW) $(ARGS)

gpu-check: install ## on a CUDA machine: the GPU tests, then train / infer / latency on the GPU (bf16 checked)
	$(PY) -m pytest tests/deploy/test_cuda.py -p no:cacheprovider -rs
	$(GRIP) bench train infer latency --device cuda --precision bf16-mixed --raw $(RAW) $(ARGS)

clean: ## remove the venv, prepared data, runs and caches
	rm -rf $(VENV) $(OUT) $(RUNS) .pytest_cache .ruff_cache wandb lightning_logs
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
