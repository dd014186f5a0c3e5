# paramlearn_ros — set-up, demo and tests. Every ROS process stays on loopback.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export OPENBLAS_NUM_THREADS ?= 1
# demo and bench: a domain above the tests' blocks (1 .. 217, test/ros_fixtures.py)
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import os, random; random.seed(os.getpid()); print(random.randint(223, 232))')

INTERFACES := paramlearn_interfaces
INTERFACE_FILES := $(INTERFACES)/package.xml $(INTERFACES)/CMakeLists.txt \
	$(INTERFACES)/cmake/wheel_include_dirs.cmake \
	$(wildcard $(INTERFACES)/srv/*.srv $(INTERFACES)/action/*.action)
PREFIX := $(abspath $(VENV))
CONTROL_MSGS := control_msgs
CONTROL_MSGS_FILES := $(CONTROL_MSGS)/package.xml $(CONTROL_MSGS)/CMakeLists.txt \
	$(CONTROL_MSGS)/cmake/wheel_include_dirs.cmake \
	$(wildcard $(CONTROL_MSGS)/msg/*.msg $(CONTROL_MSGS)/srv/*.srv $(CONTROL_MSGS)/action/*.action)
# The first prefix of AMENT_PREFIX_PATH, other than the venv, that has a control_msgs (a sourced
# ROS 2): where there is one, ours is not built, so that it never shadows the real one.
CONTROL_MSGS_SOURCED = $(shell for prefix in $$(printf '%s' "$$AMENT_PREFIX_PATH" | tr : ' '); do \
	if [ -d "$$prefix/share/control_msgs" ] && \
		[ "$$(realpath -m "$$prefix")" != "$$(realpath -m $(PREFIX))" ]; then \
		echo "$$prefix"; break; fi; done)

.PHONY: demo test test-fast lint bench clean interfaces rollout $(CONTROL_MSGS)
.DEFAULT_GOAL := rollout

# The trial loop in C++ (paramlearn_ros/core/sim/_rollout.cpp, ~10 s), built in place against
# the Pinocchio, Eigen, boost.python (its converter registry) and MuJoCo of the venv; rebuilt
# when its source changes or the venv is reinstalled.
ROLLOUT := paramlearn_ros/core/sim/_rollout.so
SITE = $(shell $(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
PYINCLUDE = $(shell $(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
NUMPYINCLUDE = $(shell $(BIN)/python -c 'import numpy; print(numpy.get_include())')
CMEEL = $(SITE)/cmeel.prefix
# Baseline x86-64 code (no -march): Eigen's alignment must match the pin module's, and the
# arithmetic pin.rnea / pin.aba's (test_rollout compares the trials to the Python loop).
ROLLOUT_FLAGS = -std=c++17 -O3 -DNDEBUG -fPIC -shared -Wall -Wextra \
	-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION -DBOOST_MPL_LIMIT_LIST_SIZE=30 \
	-DBOOST_MPL_LIMIT_VECTOR_SIZE=30 -DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS \
	-DBOOST_FUSION_INVOKE_MAX_ARITY=12 -isystem $(CMEEL)/include -isystem $(CMEEL)/include/eigen3 \
	-isystem $(SITE)/mujoco/include -isystem $(PYINCLUDE) -isystem $(NUMPYINCLUDE)
ROLLOUT_LIBS = -L$(CMEEL)/lib -lpinocchio_default -lboost_python311 \
	$(SITE)/mujoco/libmujoco.so.4.0.0 -Wl,-rpath,$(CMEEL)/lib -Wl,-rpath,$(SITE)/mujoco
# The closed loop's tangent pass in C++ (paramlearn_ros/core/sim/_tangent.cpp, ~10 s), built as
# the trial loop (its flags: the derivatives are pin.computeRNEADerivatives / ABADerivatives').
TANGENT := paramlearn_ros/core/sim/_tangent.so
TANGENT_LIBS = -L$(CMEEL)/lib -lpinocchio_default -lboost_python311 -Wl,-rpath,$(CMEEL)/lib
# The identification's MAP minimisation in C++ (paramlearn_ros/core/sim/_posterior.cpp, ~10 s):
# Eigen only, built with the same flags.
POSTERIOR := paramlearn_ros/core/sim/_posterior.so

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/python requirements.txt requirements-test.txt requirements-build.txt \
		setup.py setup.cfg $(INTERFACE_FILES) $(CONTROL_MSGS_FILES)
	$(BIN)/pip install --quiet -r requirements.txt -r requirements-test.txt \
		-r requirements-build.txt
	$(MAKE) interfaces
	$(MAKE) $(CONTROL_MSGS)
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

# control_msgs (the joint trajectory controller's interfaces of ros-controls/control_msgs, Jazzy
# release, control_msgs/README.md) built the same way into the venv, ~1 min on 2 cores; skipped
# where a sourced ROS 2 already has control_msgs.
$(CONTROL_MSGS):
ifneq ($(CONTROL_MSGS_SOURCED),)
	@echo "control_msgs: $(CONTROL_MSGS_SOURCED) (AMENT_PREFIX_PATH) has control_msgs;" \
		"ours is not built (control_msgs/README.md)"
else
	rm -rf build/$(CONTROL_MSGS) && mkdir -p build
	PATH=$(PREFIX)/bin:$$PATH AMENT_PREFIX_PATH=$(PREFIX) cmake -S $(CONTROL_MSGS) \
		-B build/$(CONTROL_MSGS) -DCMAKE_INSTALL_PREFIX=$(PREFIX) -DCMAKE_PREFIX_PATH=$(PREFIX) \
		-DPython3_EXECUTABLE=$(PREFIX)/bin/python -DBUILD_TESTING=OFF \
		> build/$(CONTROL_MSGS).log 2>&1 || { cat build/$(CONTROL_MSGS).log; false; }
	PATH=$(PREFIX)/bin:$$PATH AMENT_PREFIX_PATH=$(PREFIX) cmake --build build/$(CONTROL_MSGS) \
		-j 2 >> build/$(CONTROL_MSGS).log 2>&1 || { cat build/$(CONTROL_MSGS).log; false; }
	cmake --install build/$(CONTROL_MSGS) >> build/$(CONTROL_MSGS).log
endif

$(ROLLOUT): paramlearn_ros/core/sim/_rollout.cpp paramlearn_ros/core/sim/_spec.hpp $(VENV)/.installed
	$(CXX) $(ROLLOUT_FLAGS) $< -o $@.tmp $(ROLLOUT_LIBS) && mv $@.tmp $@

$(TANGENT): paramlearn_ros/core/sim/_tangent.cpp paramlearn_ros/core/sim/_spec.hpp $(VENV)/.installed
	$(CXX) $(ROLLOUT_FLAGS) $< -o $@.tmp $(TANGENT_LIBS) && mv $@.tmp $@

$(POSTERIOR): paramlearn_ros/core/sim/_posterior.cpp paramlearn_ros/core/sim/_spec.hpp $(VENV)/.installed
	$(CXX) $(ROLLOUT_FLAGS) $< -o $@.tmp && mv $@.tmp $@

rollout: $(ROLLOUT) $(TANGENT) $(POSTERIOR)

demo: $(VENV)/.installed $(ROLLOUT) $(TANGENT) $(POSTERIOR)
	$(BIN)/paramlearn demo --out out/demo

lint: $(VENV)/.installed
	$(BIN)/flake8 paramlearn_ros test setup.py

# The suite on TEST_WORKERS processes (pytest-xdist), each test file whole on one of them (its
# module fixtures set up once); test/ros_fixtures.py gives each worker ROS domains of its own.
TEST_WORKERS ?= 2
test: $(VENV)/.installed $(ROLLOUT) $(TANGENT) $(POSTERIOR) lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile test

# While working: the pure tests (test/core, and the JTC rules of test/jtc) without those
# marked ros, slow or bench (setup.cfg), about 30 s of CPU.
test-fast: $(VENV)/.installed $(ROLLOUT) $(TANGENT) $(POSTERIOR)
	$(BIN)/python -m pytest -q test/core test/jtc -m "not ros and not slow and not bench"

bench: $(VENV)/.installed $(ROLLOUT) $(TANGENT) $(POSTERIOR)
	$(BIN)/paramlearn bench paper --json out/bench/paper.json --plots out/bench

clean:
	rm -rf $(VENV) build install log out *.egg-info $(ROLLOUT) $(TANGENT) $(POSTERIOR)
