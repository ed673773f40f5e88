# insgps_ros: `make test` and `make demo` work on a fresh machine (they create .venv).
#
# .venv is ROS 2 Jazzy's Python (3.12) with Jazzy's rclpy, message packages and Fast DDS from PyPI
# (requirements-ros.txt): the live nodes, the offline host and the tests all run in it.
# With a ROS 2 Jazzy install sourced (/opt/ros/jazzy, Ubuntu 24.04), `make venv ROS=system` makes a
# venv on the system Python that sees its rclpy instead (--system-site-packages, no ROS wheels).
ROS ?= pypi
ifeq ($(ROS),system)
PYTHON ?= /usr/bin/python3
VENV_FLAGS := --system-site-packages
ROS_REQUIREMENTS :=
else
# The first Python 3.12 that runs: on PATH, else under pyenv.
PYTHON ?= $(shell for p in python3.12 $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12); do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV_FLAGS :=
ROS_REQUIREMENTS := -r requirements-ros.txt
endif
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-jazzy-$(ROS)

.PHONY: venv test demo bench faults fuzz eval eval-real lint clean

$(STAMP): requirements.txt requirements-dev.txt requirements-ros.txt requirements-cluster.txt setup.py
	@test -n "$(PYTHON)" || { echo "make: no Python 3.12 found (ROS 2 Jazzy's Python): install it" \
		"(apt install python3.12, or pyenv install 3.12) or give make PYTHON=/path/to/python3.12" >&2; exit 2; }
	$(PYTHON) -m venv --clear $(VENV_FLAGS) $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements-dev.txt $(ROS_REQUIREMENTS)
	$(BIN)/pip install --quiet --no-deps -e . --config-settings editable_mode=compat
	@$(BIN)/python -c "import rclpy, sensor_msgs.msg, nav_msgs.msg" || { echo "make: rclpy is not" \
		"importable in $(VENV) (with ROS=system: source /opt/ros/jazzy/setup.bash first)" >&2; exit 2; }
	touch $(STAMP)

venv: $(STAMP)

# The offline tests in one process per core (pytest-xdist, a file per worker); then the live tests
# (marker `live`: node processes over real DDS) alone, so that no other test starves them.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m "not live" test
	$(BIN)/python -m pytest -q -m live test

demo: $(STAMP)
	$(BIN)/insgps demo --out results

# `make bench`: speed and memory benchmark, offline and live over DDS (not part of `make test`). Simulates 20- and 60-minute
# bags (and 60 s at 100, 400, 1000 Hz for the live part) into bench/out/ once (~2 GB with the outputs),
# prints the table, writes bench/results.json.
bench: $(STAMP)
	$(BIN)/python bench/bench.py
	$(BIN)/python bench/wakeup.py

# `make faults`: the fault and alignment evaluations (not part of `make test`; about 10 min):
# IMU gaps, a loss in an outage, a GNSS offset, a frozen receiver; alignment at 0.4 and 5 m/s.
faults: $(STAMP)
	$(BIN)/python bench/faults.py
	$(BIN)/python bench/alignment.py

# `make fuzz` (issue 19; not part of `make test`; about 25 min): the property-based tests of the
# decoders and component inputs with many more examples, then the live hostile matrix
# (bench/hostile.py: fusion_node fed by insgps play while a second participant publishes malformed,
# absurd and mis-stamped messages on every input, and bad parameter values).
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q -p no:cacheprovider test/test_hostile.py
	$(BIN)/python bench/hostile.py

# `make eval`: the accuracy Monte Carlo (issue 11; not part of `make test`): harbour_patrol with a
# 60 s GNSS outage in a turn, tactical/industrial/consumer, 15 vs 21 states, forward and smoothed,
# and the error budget at the end of the outage. SEEDS=20 by default (about 40 min on 2 cores).
SEEDS ?= 20
eval: $(STAMP)
	nice -n 5 $(BIN)/python bench/eval.py --seeds $(SEEDS) --budget --json bench/eval_results.json

# `make eval-real`: outages cut into the real recordings of ../shared/data (and BAGS="BAG:PARAMS ..."),
# bridged against the withheld fixes beside the hold and constant-velocity baselines (issue 23; a few minutes).
BAGS ?=
eval-real: $(STAMP)
	$(BIN)/python bench/eval_real.py $(BAGS) --json bench/eval_real.json --plot docs

# `make lint`: ruff over everything, and mypy over the rclpy layer (insgps_ros/ros) against the
# real Jazzy rclpy in .venv.
lint: $(STAMP)
	$(BIN)/ruff check insgps_ros test bench
	$(BIN)/mypy insgps_ros/ros

clean:
	rm -rf $(VENV) results build install log *.egg-info
