# The two commands: `make run` starts the simulator, `make test` runs the whole suite.
# Both create .venv when it is missing and install the project into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint format bench fuzz soak venv clean arduplane px4 test-autopilots

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/sitl run $(ARGS)

test: $(STAMP)
	# --- headless Chromium for tests/test_view.py (Debian's package; needs root) ---
	command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium)
	# --- end headless Chromium ---
	# --- docker-compose for tests/test_zenoh.py (validates docker/compose.yaml; Debian's package) ---
	command -v docker-compose >/dev/null || (apt-get update -qq && apt-get install -y -qq docker-compose)
	# --- end docker-compose ---
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# ArduPlane SITL from public ArduPilot source, built outside the repository
# (bridge/build/arduplane.sh documents SRC, OUT, ARDUPILOT_GIT, ARDUPILOT_REF, GIT_MIRROR).
arduplane:
	bridge/build/arduplane.sh $(SRC)

# PX4 SITL from public PX4 source, built outside the repository (bridge/build/px4.sh).
px4:
	bridge/build/px4.sh $(SRC)

# Only the tests that fly the real autopilots (ARDUPLANE=<binary>, PX4_BUILD=<build folder>;
# each skips without its own).
test-autopilots: $(STAMP)
	$(BIN)/python -m pytest -m autopilot $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/sitl bench

# An hour of simulated time at full speed with every kind of client attached, memory and
# file descriptors watched (bench/bench_soak.py; ARGS="--speedup 30" for a longer wall soak).
soak: $(STAMP)
	$(BIN)/python bench/bench_soak.py $(ARGS)

# Every input fuzzed at length (tests/fuzz/run.py; RUNS inputs per target, default 10^6):
# prints per target the inputs, crashes, NaN states and outcomes; crashes land in
# tests/fuzz/crashes/.
RUNS ?= 1000000
fuzz: $(STAMP)
	$(BIN)/python tests/fuzz/run.py all --runs $(RUNS)

clean:
	rm -rf $(VENV) build *.egg-info
