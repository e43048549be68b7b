# The reproducible run and the test suite. Each target makes its own virtual environment
# from this project's files; nothing needs to be installed by hand.

PYTHON   ?= python3
VENV     ?= .venv
BIN      := $(VENV)/bin
STAMP    := $(VENV)/.installed
OUT      ?= build
DATA     ?=
CONTRACT ?=
EPISODES ?= 200
SEED     ?= 0
FAULTS   ?= realistic
WORKERS  ?= 2
PYTEST_ARGS ?=
# make test runs the test files on TEST_JOBS processes (pytest-xdist, one file per process);
# TEST_JOBS=0 runs them all in one process.
TEST_JOBS   ?= 2

FORMATS  ?= lerobot rlds
# Options of each stage; changing one re-runs that stage and everything after it.
SYNTH_OPTS     ?= --episodes $(EPISODES) --seed $(SEED) --faults $(FAULTS)
VALIDATE_OPTS  ?=
CLEAN_OPTS     ?= --repair quaternions,resample,retime
# trim runs between clean and dedup only when asked: TRIM=1 (idle ends) or TRIM_OPTS (e.g. --inside).
TRIM           ?=
TRIM_OPTS      ?=
DEDUP_OPTS     ?=
FILTER_OPTS    ?=
SPLIT_OPTS     ?=
NORMALIZE_OPTS ?=
PROBE_OPTS     ?=
PROBE          ?=
EXPORT_OPTS    ?=

DEMOCLI_VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
STAMPS := $(OUT)/.stamps

# With no DATA, the embedded default: a deterministic synthetic sample with faults.
ifeq ($(strip $(DATA)),)
RAW := $(OUT)/00-sample
CONTRACT_DEP := $(if $(strip $(CONTRACT)),$(CONTRACT),)
else
RAW := $(DATA)
CONTRACT_DEP := $(if $(strip $(CONTRACT)),$(CONTRACT),$(wildcard $(DATA)/contract.yaml))
# Which data validate read: DATA's absolute path and a fingerprint of its listing (every file's
# path, size and modification time), so another folder, or files changed inside this one, re-run
# validate even when DATA is older than the build (a folder's own mtime says neither).
DATA_ID := data=$(abspath $(DATA)) listing=$(shell find -H $(DATA) -type f -printf '%P %s %T@\n' 2>/dev/null | LC_ALL=C sort | sha256sum | cut -c1-16)
endif
CONTRACT_OPT := $(if $(strip $(CONTRACT)),--contract $(CONTRACT),)

# A stamp holds a stage's options and democli's version. It is rewritten (at parse time)
# only when that text changes, so its mtime says exactly when the stage must run again: a
# folder's mtime alone would miss a changed option or an upgrade. $(1): name, $(2): text.
# Under `make -n` nothing is written: a stamp whose text changed stands as the phony FORCE.
DRY_RUN := $(findstring n,$(firstword -$(MAKEFLAGS)))
stamp_text = '$(2) democli=$(DEMOCLI_VERSION)'
stamp = $(if $(DRY_RUN),$(shell printf '%s\n' $(stamp_text) | cmp -s - $(STAMPS)/$(1) && echo $(STAMPS)/$(1) || echo FORCE),$(shell \
	mkdir -p $(STAMPS) && printf '%s\n' $(stamp_text) > $(STAMPS)/$(1).new && \
	{ cmp -s $(STAMPS)/$(1).new $(STAMPS)/$(1) && rm -f $(STAMPS)/$(1).new || mv $(STAMPS)/$(1).new $(STAMPS)/$(1); })$(STAMPS)/$(1))

EXPORTS := $(foreach f,$(FORMATS),$(OUT)/07-export-$(f))
FINAL   := $(OUT)/06-normalize

.PHONY: all dataset dataset-status probe test fuzz test-chromium venv clean bench bench-quick help lint constraints FORCE
FORCE:
all: dataset

help:
	@echo "make dataset   run the pipeline (default: on a generated sample) into $(OUT)/"
	@echo "               DATA=folder CONTRACT=file OUT=dir FORMATS='lerobot rlds' WORKERS=n"
	@echo "make probe     train the BC probe on $(OUT)/06-normalize (PROBE=1 make dataset runs it too)"
	@echo "make test      run the test suite"
	@echo "make lint      ruff (check and format), mypy and the import layers (pyproject.toml)"
	@echo "make bench     run the benchmarks (bench/RESULTS.md); make bench-quick the small sizes"
	@echo "make fuzz      search anew for crashes (atheris, hypothesis) FUZZ_SECONDS each; make test replays a fixed search"
	@echo "make clean     remove $(OUT)/ (the build outputs) and nothing else"

venv: $(STAMP)

# Pinned by constraints.txt: byte-for-byte outputs depend on the numpy, h5py and pyarrow versions.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --retries 5 --upgrade pip
	$(BIN)/python -m pip install --quiet --retries 5 -c constraints.txt -e '.[dev]'
	# An editable install leaves src/ uncompiled: without this every process (each worker
	# too) compiles democli's source again wherever bytecode is not written back.
	$(BIN)/python -m compileall -q src
	touch $@

# Regenerate the pins from the current venv after changing dependencies (then run make test).
constraints: $(STAMP)
	$(BIN)/python .ci/constraints.py > constraints.txt

# What ruff checks and formats: every Python file.
LINT_PATHS   ?= src tests bench fuzz interop .ci
FORMAT_PATHS ?= src tests bench fuzz interop .ci

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(FORMAT_PATHS)
	$(BIN)/mypy
	$(BIN)/lint-imports

# Every stage writes a new version folder (atomically; --force replaces the stale one when
# make decides it is out of date) and its report as text beside it.
$(OUT)/00-sample: $(call stamp,00-sample,$(SYNTH_OPTS)) | $(STAMP)
	rm -rf $@
	$(BIN)/democli synth $@ $(SYNTH_OPTS) --workers $(WORKERS)

$(OUT)/01-validate: $(RAW) $(CONTRACT_DEP) $(call stamp,01-validate,$(DATA_ID) $(CONTRACT_OPT) $(VALIDATE_OPTS)) | $(STAMP)
	$(BIN)/democli validate $(RAW) -o $@ --force $(CONTRACT_OPT) $(VALIDATE_OPTS) --workers $(WORKERS) --report-file $@.txt

$(OUT)/02-clean: $(OUT)/01-validate $(call stamp,02-clean,$(CLEAN_OPTS)) | $(STAMP)
	$(BIN)/democli clean $< -o $@ --force $(CLEAN_OPTS) --workers $(WORKERS) --report-file $@.txt

$(OUT)/02-trim: $(OUT)/02-clean $(call stamp,02-trim,$(TRIM_OPTS)) | $(STAMP)
	$(BIN)/democli trim $< -o $@ --force $(TRIM_OPTS) --workers $(WORKERS) --report-file $@.txt

DEDUP_IN := $(if $(strip $(TRIM)$(TRIM_OPTS)),$(OUT)/02-trim,$(OUT)/02-clean)

# (the stamp names trim's output when it is dedup's input, so turning trim off re-runs dedup)
$(OUT)/03-dedup: $(DEDUP_IN) $(call stamp,03-dedup,$(DEDUP_OPTS)$(if $(strip $(TRIM)$(TRIM_OPTS)), after-trim,)) | $(STAMP)
	$(BIN)/democli dedup $< -o $@ --force $(DEDUP_OPTS) --workers $(WORKERS) --report-file $@.txt

$(OUT)/04-filter: $(OUT)/03-dedup $(call stamp,04-filter,$(FILTER_OPTS)) | $(STAMP)
	$(BIN)/democli filter $< -o $@ --force $(FILTER_OPTS) --workers $(WORKERS) --report-file $@.txt

$(OUT)/05-split: $(OUT)/04-filter $(call stamp,05-split,$(SPLIT_OPTS)) | $(STAMP)
	$(BIN)/democli split $< -o $@ --force $(SPLIT_OPTS) --workers $(WORKERS) --report-file $@.txt

$(OUT)/06-normalize: $(OUT)/05-split $(call stamp,06-normalize,$(NORMALIZE_OPTS)) | $(STAMP)
	$(BIN)/democli normalize $< -o $@ --force $(NORMALIZE_OPTS) --workers $(WORKERS) --report-file $@.txt

# The final validation (docs/probe.md): a BC policy trained on the train split, judged on val.
# Off in `make dataset` unless PROBE=1; its version beside 06-normalize holds reports/probe.json.
$(OUT)/06-probe: $(FINAL) $(call stamp,06-probe,$(PROBE_OPTS)) | $(STAMP)
	$(BIN)/democli probe $< -o $@ --force $(PROBE_OPTS) --workers $(WORKERS) --report-file $@.txt

probe: $(OUT)/06-probe

$(OUT)/07-export-%: $(FINAL) $(call stamp,07-export,$(EXPORT_OPTS)) | $(STAMP)
	$(BIN)/democli export $< --to $* -o $@ --force $(EXPORT_OPTS)

# The summary is a file too, so a second `make dataset` has nothing to do.
$(OUT)/summary.txt: $(FINAL) $(EXPORTS)
	$(BIN)/democli summary $(FINAL) $(EXPORTS) > $@.tmp && mv $@.tmp $@
	@cat $@

# The dataset drawn into one self-contained page (democli report; matplotlib is in the dev extra).
$(OUT)/report.html: $(FINAL) | $(STAMP)
	$(BIN)/democli report $(FINAL) -o $@ --force --workers $(WORKERS)

# Before the chain: what it will redo and why (democli status); says nothing while OUT is new.
dataset-status: | $(STAMP)
	@if [ -d $(OUT) ]; then $(BIN)/democli status $(OUT) || true; fi

dataset: dataset-status $(OUT)/summary.txt $(OUT)/report.html $(if $(strip $(PROBE)),$(OUT)/06-probe,)

test: $(STAMP) test-chromium
	$(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile $(PYTEST_ARGS)

# The HTML report is rendered in headless Chromium by the tests; under CI=true that test fails
# rather than skips, so CI installs Debian's chromium where it may (as root with apt-get).
# An open-ended search: the atheris harnesses for FUZZ_SECONDS each from a random seed and the
# property tests drawing new examples (make test replays a fixed search).
FUZZ_SECONDS ?= 300
fuzz: $(STAMP)
	DEMOCLI_FUZZ_SECONDS=$(FUZZ_SECONDS) $(BIN)/python -m pytest -q -s tests/test_fuzz.py $(PYTEST_ARGS)

test-chromium:
	@if command -v chromium >/dev/null 2>&1; then echo "chromium: $$(command -v chromium)"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		{ apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 || \
		  { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1; }; } \
		&& echo "chromium installed with apt-get (the report is rendered headless in tests)" \
		|| echo "NOTE: could not install chromium; the report rendering test skips locally and fails under CI=true"; \
	else echo "NOTE: no chromium and no root apt-get; the report rendering test skips locally and fails under CI=true"; fi

# Every comparison in bench/, written to bench/RESULTS.md; bench-quick runs the small sizes only.
bench: $(STAMP)
	$(BIN)/python bench/run.py

bench-quick: $(STAMP)
	$(BIN)/python bench/run.py --quick

clean:
	rm -rf $(OUT)

# ---- Interop: every export loaded by its real consumer, each in its own venv ----------------
# A consumer whose packages cannot be installed (registry unreachable) is reported SKIPPED
# loudly and the target goes on; any other failure (import, mismatch) fails the target.
INTEROP      ?= .venv-interop
INTEROP_OUT  ?= $(OUT)/interop
PYTHON311    ?= $(shell (command -v python3.11 >/dev/null 2>&1 && python3.11 -c '' 2>/dev/null && command -v python3.11) || ls $$HOME/.pyenv/versions/3.11*/bin/python3.11 2>/dev/null | tail -1)
PYTHON312    ?= $(shell (command -v python3.12 >/dev/null 2>&1 && python3.12 -c '' 2>/dev/null && command -v python3.12) || ls $$HOME/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null | tail -1)
INTEROP_EPISODES ?= 24
TRAIN_ARGS = --dataset.repo_id=democli/export --dataset.root=$(INTEROP_OUT)/lerobot --policy.device=cpu \
	--policy.push_to_hub=false --policy.pretrained_backbone_weights=null --steps=2 --batch_size=2 \
	--num_workers=0 --save_checkpoint=false --wandb.enable=false --log_freq=1
# pip's messages when a registry cannot be reached: the only reason a consumer may be skipped.
NET_ERRORS := NewConnectionError|Max retries exceeded|Temporary failure in name resolution|Could not fetch URL|ConnectTimeout|ReadTimeoutError|Network is unreachable|No matching distribution found

.PHONY: test-interop interop-ffmpeg interop-venvs interop-data interop-lerobot interop-lerobot-train interop-rlds interop-robomimic interop-layouts interop-labelstudio interop-package interop-real interop-real-check interop-surgery-data

# Makes (or reuses) $(INTEROP)/<name> from interop/requirements-<name>.txt with interpreter $(2).
# Leaves $(INTEROP)/<name>/.installed on success, $(INTEROP)/<name>/.skipped when pip failed.
define interop_venv
	@mkdir -p $(INTEROP)
	@if [ -f $(INTEROP)/$(1)/.installed ] && [ $(INTEROP)/$(1)/.installed -nt interop/requirements-$(1).txt ]; then \
		echo "interop venv $(1): ready"; \
	elif [ -z "$(2)" ]; then \
		echo "SKIPPED: could not install $(1): no suitable Python interpreter (set PYTHON311/PYTHON312)"; \
		mkdir -p $(INTEROP)/$(1) && touch $(INTEROP)/$(1)/.skipped; \
	else \
		rm -f $(INTEROP)/$(1)/.skipped; \
		( test -x $(INTEROP)/$(1)/bin/python || $(2) -m venv $(INTEROP)/$(1) ) && \
		$(INTEROP)/$(1)/bin/python -m pip install --quiet --retries 5 -r interop/requirements-$(1).txt \
			-e . > $(INTEROP)/$(1).log 2>&1 && touch $(INTEROP)/$(1)/.installed \
		|| { tail -5 $(INTEROP)/$(1).log; \
		     if grep -qiE "$(NET_ERRORS)" $(INTEROP)/$(1).log; then \
		       echo "SKIPPED: could not install $(1): package registry unreachable (see $(INTEROP)/$(1).log)"; \
		       touch $(INTEROP)/$(1)/.skipped; \
		     else echo "FAILED: installing $(1) failed for a reason other than the network"; exit 1; fi; }; \
	fi
endef

interop-venvs:
	$(call interop_venv,lerobot,$(PYTHON312))
	$(call interop_venv,rlds,$(PYTHON311))
	$(call interop_venv,robomimic,$(PYTHON311))
	$(call interop_venv,labelstudio,$(PYTHON311))
	$(call interop_venv,package,$(PYTHON311))

# A small synthetic dataset, carried through the real chain, exported to every format.
interop-data: $(STAMP)
	rm -rf $(INTEROP_OUT)
	$(BIN)/democli synth $(INTEROP_OUT)/00-raw --episodes $(INTEROP_EPISODES) --seed 3 --faults none --workers $(WORKERS)
	$(BIN)/democli validate $(INTEROP_OUT)/00-raw -o $(INTEROP_OUT)/01-validate --workers $(WORKERS) --report-file $(INTEROP_OUT)/01-validate.txt
	$(BIN)/democli split $(INTEROP_OUT)/01-validate -o $(INTEROP_OUT)/02-split --workers $(WORKERS)
	$(BIN)/democli normalize $(INTEROP_OUT)/02-split -o $(INTEROP_OUT)/03-normalize --workers $(WORKERS)
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot -o $(INTEROP_OUT)/lerobot
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --split-layout separate -o $(INTEROP_OUT)/lerobot-separate
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --video -o $(INTEROP_OUT)/lerobot-video
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --video --codec h264 -o $(INTEROP_OUT)/lerobot-h264
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to rlds -o $(INTEROP_OUT)/rlds
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to rlds --split-layout separate -o $(INTEROP_OUT)/rlds-separate
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to robomimic -o $(INTEROP_OUT)/robomimic
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to act -o $(INTEROP_OUT)/act
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to diffusion-policy -o $(INTEROP_OUT)/diffusion-policy
	$(MAKE) --no-print-directory interop-surgery-data

# Episode surgery (docs/trim.md, docs/merge.md, export --fps / --image-size): a trimmed and a merged
# version, each split and normalised again, and the version downsampled and resized at export.
SURGERY := $(INTEROP_OUT)/surgery
interop-surgery-data:
	$(BIN)/democli trim $(INTEROP_OUT)/01-validate --inside -o $(SURGERY)/trim-1 --workers $(WORKERS)
	$(BIN)/democli split $(SURGERY)/trim-1 -o $(SURGERY)/trim-2 --workers $(WORKERS)
	$(BIN)/democli normalize $(SURGERY)/trim-2 -o $(SURGERY)/trim-3 --workers $(WORKERS)
	$(BIN)/democli synth $(SURGERY)/batch-raw --episodes 6 --seed 11 --faults none --workers $(WORKERS)
	$(BIN)/democli validate $(SURGERY)/batch-raw -o $(SURGERY)/batch-1 --workers $(WORKERS)
	$(BIN)/democli merge $(INTEROP_OUT)/01-validate $(SURGERY)/batch-1 -o $(SURGERY)/merge-1 --workers $(WORKERS)
	$(BIN)/democli split $(SURGERY)/merge-1 -o $(SURGERY)/merge-2 --workers $(WORKERS)
	$(BIN)/democli normalize $(SURGERY)/merge-2 -o $(SURGERY)/merge-3 --workers $(WORKERS)
	for v in trim merge; do \
		$(BIN)/democli export $(SURGERY)/$$v-3 --to lerobot -o $(SURGERY)/$$v-lerobot && \
		$(BIN)/democli export $(SURGERY)/$$v-3 --to rlds -o $(SURGERY)/$$v-rlds || exit 1; done
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --fps 5 -o $(SURGERY)/fps-lerobot
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to rlds --fps 5 -o $(SURGERY)/fps-rlds
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --image-size 64x48 -o $(SURGERY)/size-lerobot
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to lerobot --video --image-size 64x48 --image-fit crop -o $(SURGERY)/size-lerobot-video
	$(BIN)/democli export $(INTEROP_OUT)/03-normalize --to rlds --image-size 48x64 --image-fit stretch -o $(SURGERY)/size-rlds

# Runs one consumer check unless its venv was skipped. $(1)=venv, $(2)=script and arguments.
define interop_check
	@if [ -f $(INTEROP)/$(1)/.skipped ]; then \
		echo "SKIPPED: could not install $(1): consumer check not run"; \
	else \
		echo "== $(1): $(2)"; HF_HUB_OFFLINE=1 $(INTEROP)/$(1)/bin/python $(2) || exit 1; \
	fi
endef

interop-lerobot:
	$(call interop_check,lerobot,interop/check_lerobot.py $(INTEROP_OUT)/lerobot $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(INTEROP_OUT)/lerobot-separate $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(INTEROP_OUT)/lerobot-video $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(INTEROP_OUT)/lerobot-h264 $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(SURGERY)/trim-lerobot $(SURGERY)/trim-3)
	$(call interop_check,lerobot,interop/check_lerobot.py $(SURGERY)/merge-lerobot $(SURGERY)/merge-3)
	$(call interop_check,lerobot,interop/check_lerobot.py $(SURGERY)/fps-lerobot $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(SURGERY)/size-lerobot $(INTEROP_OUT)/03-normalize)
	$(call interop_check,lerobot,interop/check_lerobot.py $(SURGERY)/size-lerobot-video $(INTEROP_OUT)/03-normalize)

# The strongest proof that policies train on the export: two CPU steps of ACT and of Diffusion
# Policy with lerobot-train, offline, backbones initialised randomly (no download).
interop-lerobot-train:
	$(call interop_check,lerobot,-m lerobot.scripts.lerobot_train $(TRAIN_ARGS) --policy.type=act --output_dir=$(INTEROP_OUT)/train-act)
	$(call interop_check,lerobot,-m lerobot.scripts.lerobot_train $(TRAIN_ARGS) --policy.type=diffusion --output_dir=$(INTEROP_OUT)/train-diffusion)

interop-rlds:
	$(call interop_check,rlds,interop/check_rlds.py $(INTEROP_OUT)/rlds $(INTEROP_OUT)/03-normalize)
	$(call interop_check,rlds,interop/check_rlds.py $(INTEROP_OUT)/rlds-separate $(INTEROP_OUT)/03-normalize)
	$(call interop_check,rlds,interop/check_rlds.py $(SURGERY)/trim-rlds $(SURGERY)/trim-3)
	$(call interop_check,rlds,interop/check_rlds.py $(SURGERY)/merge-rlds $(SURGERY)/merge-3)
	$(call interop_check,rlds,interop/check_rlds.py $(SURGERY)/fps-rlds $(INTEROP_OUT)/03-normalize)
	$(call interop_check,rlds,interop/check_rlds.py $(SURGERY)/size-rlds $(INTEROP_OUT)/03-normalize)

interop-robomimic:
	$(call interop_check,robomimic,interop/check_robomimic.py $(INTEROP_OUT)/robomimic $(INTEROP_OUT)/03-normalize)
	$(call interop_check,robomimic,interop/check_loader.py $(INTEROP_OUT)/03-normalize)

# Label Studio's own code (label-studio-sdk) reads democli's labelling config, tasks and
# predictions, and the hand-written export fixture the import tests use.
interop-labelstudio: $(STAMP)
	rm -rf $(INTEROP_OUT)/04-annotate $(INTEROP_OUT)/label-studio
	$(BIN)/democli annotate auto $(INTEROP_OUT)/03-normalize -o $(INTEROP_OUT)/04-annotate --workers $(WORKERS)
	$(BIN)/democli annotate export $(INTEROP_OUT)/04-annotate --label-studio -o $(INTEROP_OUT)/label-studio --workers $(WORKERS)
	$(call interop_check,labelstudio,interop/check_labelstudio.py $(INTEROP_OUT)/label-studio/labeling_config.xml $(INTEROP_OUT)/label-studio/tasks.json tests/annotate_data/label_studio_export.json)

# Each export's own load_dataset.py (batches of the documented shapes, values equal to democli's
# loader on the source, normalisation included) and visualize_episodes.ipynb (executed headless,
# five figures).
interop-package:
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/lerobot $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/lerobot-video $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/lerobot-h264 $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/lerobot-separate/train $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/lerobot-separate/val $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/rlds $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/robomimic $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/act $(INTEROP_OUT)/03-normalize)
	$(call interop_check,package,interop/check_package.py $(INTEROP_OUT)/diffusion-policy $(INTEROP_OUT)/03-normalize)

interop-layouts: $(STAMP)
	$(BIN)/python interop/check_layouts.py $(INTEROP_OUT) $(INTEROP_OUT)/03-normalize

# Every real sample with actions, as a new user runs it: the inferred draft contract, unedited,
# through `make dataset`; lerobot and tensorflow-datasets then load both exports and compare every
# value (state, action, timestamps, task, frames, the source's reward/done) with the version
# exported. The dobot sample brings a real AV1 camera; the others are a few hundred to 36k frames.
REAL_DATA    ?= ../shared/data
REAL_SAMPLES ?= lerobot/dobot_cr5_v21 lerobot/reachy2_apple_storage_v30 lerobot/unitree_g1_inspire_v21 rlds/bridge_debug
REAL_OUT     := $(INTEROP_OUT)/real
interop-real: $(STAMP)
	@if [ ! -d $(REAL_DATA) ]; then \
		if [ "$$CI" = true ]; then echo "FAILED: $(REAL_DATA) is absent (the shared real samples)"; exit 1; fi; \
		echo "SKIPPED: $(REAL_DATA) is absent: the real-sample interop check needs ../shared/data"; exit 0; fi; \
	rm -rf $(REAL_OUT); \
	for s in $(REAL_SAMPLES); do \
		out=$(REAL_OUT)/$$(basename $$s); mkdir -p $$out && echo "== real sample $$s" && \
		$(BIN)/democli contract infer $(REAL_DATA)/$$s > $$out/contract.yaml && \
		$(MAKE) --no-print-directory dataset DATA=$(REAL_DATA)/$$s CONTRACT=$$out/contract.yaml \
			OUT=$$out/build WORKERS=$(WORKERS) > $$out/make.log 2>&1 || { tail -20 $$out/make.log; exit 1; }; \
		tail -14 $$out/build/summary.txt; \
		$(MAKE) --no-print-directory interop-real-check REAL_BUILD=$$out/build || exit 1; \
	done

REAL_BUILD ?= $(REAL_OUT)/dobot_cr5_v21/build
interop-real-check:
	$(call interop_check,lerobot,interop/check_lerobot.py $(REAL_BUILD)/07-export-lerobot $(REAL_BUILD)/06-normalize)
	$(call interop_check,rlds,interop/check_rlds.py $(REAL_BUILD)/07-export-rlds $(REAL_BUILD)/06-normalize)

# lerobot's torchcodec decoder needs the system's FFmpeg libraries; without them lerobot falls
# back to PyAV (with a long warning), so a missing ffmpeg is a note, never a skip.
interop-ffmpeg:
	@if command -v ffmpeg >/dev/null 2>&1; then echo "ffmpeg: $$(command -v ffmpeg)"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		{ apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null 2>&1 || \
		  { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null 2>&1; }; } \
		&& echo "ffmpeg installed with apt-get (torchcodec decodes lerobot video)" \
		|| echo "NOTE: could not install ffmpeg; lerobot decodes video with PyAV instead"; \
	else echo "NOTE: no ffmpeg and no root apt-get; lerobot decodes video with PyAV instead"; fi

test-interop: interop-ffmpeg interop-venvs interop-data
	$(MAKE) --no-print-directory interop-layouts interop-lerobot interop-lerobot-train interop-rlds interop-robomimic interop-labelstudio interop-package interop-real
