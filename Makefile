# paramlearn_ros — set-up, demo and tests. Every ROS process stays on loopback.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export OPENBLAS_NUM_THREADS ?= 1
# demo and bench: a domain above the tests' blocks (1 .. 222, test/ros_fixtures.py)
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import os, random; random.seed(os.getpid()); print(random.randint(223, 232))')

INTERFACES := paramlearn_interfaces
INTERFACE_FILES := $(INTERFACES)/package.xml $(INTERFACES)/CMakeLists.txt \
	$(wildcard $(INTERFACES)/srv/*.srv $(INTERFACES)/action/*.action)
PREFIX := $(abspath $(VENV))

.PHONY: demo test lint bench clean interfaces

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python requirements.txt requirements-test.txt requirements-build.txt \
		setup.py setup.cfg $(INTERFACE_FILES)
	$(BIN)/pip install --quiet -r requirements.txt -r requirements-test.txt \
		-r requirements-build.txt
	$(MAKE) interfaces
	$(BIN)/pip install --quiet -e '.[robots]'
	touch $@

# paramlearn_interfaces (ament_cmake, rosidl) built from the PyPI wheels and installed into
# the venv, which is the ROS prefix: nothing to source at run time.
interfaces:
	rm -rf build/$(INTERFACES) && mkdir -p build
	PATH=$(PREFIX)/bin:$$PATH AMENT_PREFIX_PATH=$(PREFIX) cmake -S $(INTERFACES) \
		-B build/$(INTERFACES) -DCMAKE_INSTALL_PREFIX=$(PREFIX) -DCMAKE_PREFIX_PATH=$(PREFIX) \
		-DPython3_EXECUTABLE=$(PREFIX)/bin/python -DBUILD_TESTING=OFF \
		> build/$(INTERFACES).log 2>&1 || { cat build/$(INTERFACES).log; false; }
	PATH=$(PREFIX)/bin:$$PATH AMENT_PREFIX_PATH=$(PREFIX) cmake --build build/$(INTERFACES) \
		-j 2 >> build/$(INTERFACES).log 2>&1 || { cat build/$(INTERFACES).log; false; }
	cmake --install build/$(INTERFACES) >> build/$(INTERFACES).log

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
