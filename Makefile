# Two commands: `make bench` and `make test`. Each creates .venv from a fresh clone,
# installs the pinned dependency set (constraints.txt), then runs.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SUITES ?= default
# Empty: each suite's own bench_preset (see `jaxplan list`); e.g. PRESET=smoke for all.
PRESET ?=

.PHONY: install bench test test-all clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

# The native CPU code as XLA FFI targets (jaxplan/kernels/_native.py: CALVIN's backups'
# passes, the plain 2D backup, the 3D mazes' renderer; in a library of its own, the C-MuJoCo
# step of the MuJoCo tasks' C backend), compiled against the installed jaxlib's (and
# mujoco's) headers for this machine's CPU.
NATIVE := jaxplan/kernels/native/libjaxplan_native.so jaxplan/kernels/native/libjaxplan_mujoco.so
$(NATIVE) &: $(wildcard jaxplan/kernels/native/*.cc jaxplan/kernels/native/*.h) $(STAMP)
	$(BIN)/python -m jaxplan.kernels.native

install: $(STAMP) $(NATIVE)

# The default suites (those with `default = true`), each at its bench preset, into results/.
bench: $(STAMP) $(NATIVE)
	$(BIN)/jaxplan bench $(SUITES) $(if $(PRESET),--preset $(PRESET))

# The quick tier (what CI runs): every module's tests and every suite's smoke preset,
# without the tests marked `slow`.
test: $(STAMP) $(NATIVE)
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q -m "not slow"

# Everything: the quick tier plus the longer learning tests and MJX parity on every task.
test-all: $(STAMP) $(NATIVE)
	$(BIN)/python -m pytest -n 2 --dist loadgroup -q

clean:
	rm -rf $(VENV)
