# Two commands from a fresh clone: `make demo` (the main job on the sample scene) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
SCENE ?= still_life
DEMO_DIR ?= sample_data/$(SCENE)
DEMO_WS ?= work/demo

.PHONY: setup demo test lint clean bench bench-features bench-sfm bench-ba bench-depth bench-mesh bench-decode bench-report bench-scaling bench-cv-stereo bench-cv-multi bench-stereo bench-presets bench-openmvs bench-upright bench-texture bench-match bench-scale

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev,dask]"
	touch $(STAMP)

demo: setup
	$(BIN)/mvs sample $(SCENE) $(DEMO_DIR)
	$(BIN)/mvs run $(DEMO_DIR)/images $(DEMO_WS)

test: setup
	$(BIN)/python -m pytest -q -ra

lint: setup
	$(BIN)/ruff check mvs_cli tests benchmarks
	$(BIN)/ruff format --check mvs_cli tests benchmarks

clean:
	rm -rf $(VENV) work *.egg-info

bench: bench-features bench-sfm bench-ba bench-depth bench-mesh bench-decode bench-report bench-scaling bench-cv-stereo bench-cv-multi bench-stereo bench-presets bench-openmvs bench-upright bench-texture bench-match bench-scale

bench-features: setup
	$(BIN)/python benchmarks/bench_features.py

bench-sfm: setup
	$(BIN)/python benchmarks/bench_sfm.py

bench-ba: setup
	$(BIN)/python benchmarks/bench_ba.py

bench-depth: setup
	$(BIN)/python benchmarks/bench_depth.py

bench-stereo: setup
	$(BIN)/python benchmarks/bench_stereo.py

bench-mesh: setup
	$(BIN)/python benchmarks/bench_mesh.py

bench-decode: setup
	$(BIN)/python benchmarks/bench_decode.py

bench-report: setup
	$(BIN)/python benchmarks/bench_report.py

bench-scaling: setup
	$(BIN)/python benchmarks/bench_scaling.py

bench-cv-stereo: setup
	$(BIN)/python benchmarks/cv_stereo.py

bench-cv-multi: setup
	$(BIN)/python benchmarks/cv_multi.py

bench-presets: setup
	$(BIN)/python benchmarks/bench_presets.py

bench-openmvs: setup
	$(BIN)/python benchmarks/bench_openmvs.py

bench-upright: setup
	$(BIN)/python benchmarks/bench_upright.py

bench-texture: setup
	$(BIN)/python benchmarks/bench_texture.py

bench-match: setup
	$(BIN)/python benchmarks/bench_match.py

bench-scale: setup
	$(BIN)/python benchmarks/bench_scale.py
