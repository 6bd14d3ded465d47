# landmark-mapper: set-up, demo, tests, benchmarks. Every target does its own set-up.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SAMPLE := samples/hololens-000
DATA   := ../shared/data

.PHONY: setup demo test test-slow test-all bench clean

setup: $(STAMP)

# Re-runs only when pyproject.toml or the system-dependency script changed.
$(STAMP): pyproject.toml .ci/system-deps
	./.ci/system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: setup
	$(BIN)/lmap build $(SAMPLE)/images --calibration $(SAMPLE)/K.txt --align-to $(SAMPLE)/poses.txt -o out/demo
	@echo
	$(BIN)/lmap evaluate-map out/demo --gt $(SAMPLE)/poses.txt

test: setup
	$(BIN)/python -m pytest

test-slow: setup
	$(BIN)/python -m pytest -m slow

test-all: setup
	$(BIN)/python -m pytest -m ''

bench: setup
	$(BIN)/python benchmarks/bench_detect.py
	$(BIN)/python benchmarks/bench_mapper.py --data $(DATA)
	$(BIN)/python benchmarks/bench_localize.py --data $(DATA) --json out/bench/localize.json
	$(BIN)/python benchmarks/bench_bags.py
	$(BIN)/python benchmarks/bench_init.py --data $(DATA)
	$(BIN)/python benchmarks/bench_retrieval.py
	$(BIN)/python benchmarks/bench_scaling.py
	$(BIN)/python benchmarks/bench_long.py --data $(DATA) --synthetic 300,1000 --no-plain-above 300

clean:
	rm -rf out .pytest_cache
