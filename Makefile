PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint fuzz demo bench dist protos clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[dev,onnx]'
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest -q -n auto --dist loadfile

lint: install
	$(BIN)/ruff check .

# The suite's hypothesis tests replay fixed examples (tests/conftest.py, profile `ci`). This explores instead:
# FUZZ_ROUNDS runs of every hypothesis test, each with fresh random draws; what fails is kept in .hypothesis/
# and replayed first next time. Make a failure found here a fixed @example (or fix the code) before it lands.
FUZZ_ROUNDS ?= 5
fuzz: install
	for round in $$(seq $(FUZZ_ROUNDS)); do \
		HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest -q -n auto --dist loadfile -m hypothesis -p no:cacheprovider || exit 1; \
	done

# The whole pipeline on this machine in ~15 minutes: simulate, train, evaluate beside constant velocity, render.
# DEMO_ARGS passes options on, e.g. make demo DEMO_ARGS="--seed 31 --out runs/demo_31".
DEMO_ARGS ?=
demo: install
	$(BIN)/python -m ofmpnet.cli demo $(DEMO_ARGS)

bench: install
	$(BIN)/python benchmarks/grids.py

# The sdist and the wheel into dist/, in build's isolated environment, and the metadata an index shows checked.
# tests/test_wheel.py installs such a wheel into a fresh venv and runs the toolkit from a folder outside the clone.
dist: install
	rm -rf dist
	$(BIN)/python -m build --outdir dist .
	$(BIN)/twine check --strict dist/*

# Regenerates src/ofmpnet/protos/*_pb2.py in a venv of its own. grpcio-tools 1.74 emits protobuf 6.31
# gencode, which runs on every protobuf runtime from 6.31.1 on (the floor in pyproject.toml).
protos:
	test -x .protoc-venv/bin/python || $(PYTHON) -m venv .protoc-venv
	.protoc-venv/bin/pip install -q "grpcio-tools==1.74.*"
	.protoc-venv/bin/python -m grpc_tools.protoc -Isrc --python_out=src --pyi_out=src src/ofmpnet/protos/*.proto

clean:
	rm -rf $(VENV) .protoc-venv build dist src/*.egg-info
