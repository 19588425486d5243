# NBF: every target sets up what it needs; all are idempotent.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
BLENDER_EXT = $(shell $(PY) -c "import bpy, os; print(os.path.join(bpy.utils.system_resource('SCRIPTS'), 'addons_core', 'bl_pkg', 'cli', 'blender_ext.py'))" 2>/dev/null | tail -n 1)

.PHONY: setup demo test bench package clean

setup: $(STAMP)

$(STAMP): requirements.txt
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (bpy 5.0.1 is built for Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	touch $(STAMP)

demo: setup
	$(PY) -m nbf_addon demo --out out/demo

test: setup
	$(PY) -m pytest -q tests

bench: setup
	$(PY) benchmarks/run.py $(if $(filter 1,$(QUICK)),--quick,) --out out/bench

package: setup
	@test -n "$(BLENDER_EXT)" || { echo "cannot find Blender's blender_ext.py: does .venv/bin/python import bpy?"; exit 1; }
	$(PY) $(BLENDER_EXT) validate .
	mkdir -p dist
	$(PY) $(BLENDER_EXT) build --source-dir . --output-dir dist

clean:
	rm -rf out dist .pytest_cache
