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

# With no DATA, the embedded default: a deterministic synthetic sample with faults.
ifeq ($(strip $(DATA)),)
RAW := $(OUT)/00-sample
else
RAW := $(DATA)
endif
CONTRACT_OPT := $(if $(strip $(CONTRACT)),--contract $(CONTRACT),)

.PHONY: all dataset test venv clean bench help
all: dataset

help:
	@echo "make dataset   run the pipeline (default: on a generated sample) into $(OUT)/"
	@echo "make test      run the test suite"
	@echo "make bench     run the benchmarks"
	@echo "make clean     remove $(OUT)/ (the build outputs) and nothing else"

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --retries 5 --upgrade pip
	$(BIN)/python -m pip install --quiet --retries 5 -e '.[dev]'
	touch $@

$(OUT)/00-sample: | $(STAMP)
	$(BIN)/democli synth $@ --episodes $(EPISODES) --seed $(SEED) --faults $(FAULTS) --workers $(WORKERS)

$(OUT)/01-validate: $(RAW) $(STAMP)
	$(BIN)/democli validate $(RAW) -o $@ --force $(CONTRACT_OPT) --workers $(WORKERS) \
		--report-file $(OUT)/01-validate.txt

dataset: $(OUT)/01-validate
	@$(BIN)/democli info $(OUT)/01-validate

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/validate.py

clean:
	rm -rf $(OUT)
