# Two commands on a fresh machine (Debian 12 / Python 3.11 or 3.12, no system ROS):
#   make demo   set up .venv and run the main job (closed-loop fault-accommodation demo)
#   make test   set up .venv and run every test
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The venv is itself an ament prefix (the ros-jazzy-* wheels install share/ament_index there).
# Every DDS participant stays on loopback, in a domain of its own.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg

.PHONY: setup test test-kernels fuzz demo bench bench-allocation bench-node bench-replay bench-suite clean

# The golden tests again under other OpenBLAS kernels than the machine's own: the float tuning
# topics differ in the last bit between kernels, and a golden must hold on any CPU
# (bag/compare.py: what a golden promises). About 20 s per kernel.
KERNELS ?= Prescott SkylakeX
GOLDEN_TESTS := test/test_bag_replay.py::test_replay_reproduces_every_golden \
	test/test_bag_io.py::test_goldens_agree_with_the_core_offline

$(BIN)/.requirements-stamp: requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -r requirements.txt
	touch $@

setup: $(BIN)/.requirements-stamp
	$(BIN)/pip install --quiet --no-deps --no-build-isolation --force-reinstall .

test: setup
	$(BIN)/python -m pytest -q test
	$(MAKE) --no-print-directory test-kernels

test-kernels:
	@for kernel in $(KERNELS); do \
	  echo "golden tests with OPENBLAS_CORETYPE=$$kernel"; \
	  OPENBLAS_CORETYPE=$$kernel $(BIN)/python -m pytest -q $(GOLDEN_TESTS) || exit 1; \
	done

# The core against the independent reference at dPhi (test/fuzz_exactness.py: what it draws,
# its exit codes). SEEDS="FIRST LAST"; 20,000 seeds take about 22 minutes.
SEEDS ?= 0 5000
fuzz: setup
	$(BIN)/python test/fuzz_exactness.py --seeds $(SEEDS)

demo: setup
	$(BIN)/sim_trial --demo --output-dir out/demo

# Benchmarks print ratios against a baseline measured in the same run (machines are noisy).
bench: bench-allocation bench-node bench-replay bench-suite

bench-allocation: setup
	$(BIN)/python bench/bench_allocation.py

bench-node: setup
	$(BIN)/python bench/bench_node_latency.py

bench-replay: setup
	$(BIN)/python bench/bench_replay.py

bench-suite: setup
	$(BIN)/python bench/bench_suite.py

clean:
	rm -rf build install log out
