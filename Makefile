# paramlearn_ros — set-up, demo and tests. Every ROS process stays on loopback.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export OPENBLAS_NUM_THREADS ?= 1
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import os, random; random.seed(os.getpid()); print(random.randint(1, 200))')

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python requirements.txt requirements-test.txt setup.py setup.cfg
	$(BIN)/pip install --quiet -r requirements.txt -r requirements-test.txt
	$(BIN)/pip install --quiet -e '.[robots]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/paramlearn demo --out out/demo

lint: $(VENV)/.installed
	$(BIN)/flake8 paramlearn_ros test setup.py

test: $(VENV)/.installed lint
	$(BIN)/python -m pytest -q test

bench: $(VENV)/.installed
	$(BIN)/paramlearn bench paper --json out/bench/paper.json --plots out/bench

clean:
	rm -rf $(VENV) build install log out *.egg-info
