# angtri: `make reconstruct` runs the main job on the bundled fixtures,
# `make test` runs the tests; both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
OUT ?= out

.PHONY: install install-test test reconstruct bench fixtures clean

install: $(STAMP)

# the package and what it imports, Dask's distributed (`triangulate
# --scheduler`; its `dask scheduler` and `dask worker` commands), and numba's
# compiled kernels
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dask]'
	$(BIN)/python -m angtri.warmup
	@touch $@

install-test: $(TEST_STAMP)

# the tests' extra: pytest, hypothesis, and Open3D and trimesh to read the
# PLY files back (Open3D needs the system's libusb-1.0); Debian's chromium
# loads report.html's 3-D view in a real headless browser (that test skips
# without it)
$(TEST_STAMP): $(STAMP)
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing libusb-1.0-0 (needed by Open3D, for the tests)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "Open3D needs libusb-1.0-0: run 'sudo apt-get install -y libusb-1.0-0', then make again"; exit 1; \
	  fi; \
	fi
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing chromium (the tests load report.html in it, headless)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else \
	    echo "note: without chromium ('sudo apt-get install -y chromium') the report's browser test skips"; \
	  fi; \
	fi
	$(BIN)/python -m pip install -q -e '.[test,dask]'
	@touch $@

test: install-test
	$(BIN)/python -m pytest -q

reconstruct: install
	$(BIN)/angtri retriangulate data_fixtures/pinhole_model -o $(OUT)/pinhole --overwrite
	$(BIN)/angtri retriangulate data_fixtures/fisheye_model -o $(OUT)/fisheye --overwrite
	$(BIN)/angtri retriangulate data_fixtures/equirect_model -o $(OUT)/equirect --overwrite
	$(BIN)/angtri pair data_fixtures/pair_fisheye/image0.jpg data_fixtures/pair_fisheye/image1.jpg \
	  --pose data_fixtures/pair_fisheye/pose.json -o $(OUT)/pair_fisheye --overwrite
	$(BIN)/angtri pair data_fixtures/pair_equirect/image0.jpg data_fixtures/pair_equirect/image1.jpg \
	  --pose data_fixtures/pair_equirect/pose.json -o $(OUT)/pair_equirect --overwrite
	$(BIN)/angtri triangulate data_fixtures/multiview_fisheye/model --images data_fixtures/multiview_fisheye/images \
	  -o $(OUT)/triangulate_fisheye --overwrite
	$(BIN)/angtri triangulate data_fixtures/multiview_equirect/model --images data_fixtures/multiview_equirect/images \
	  -o $(OUT)/triangulate_equirect --overwrite
	$(BIN)/angtri triangulate data_fixtures/multiview_fisheye/transforms.json -o $(OUT)/triangulate_nerfstudio --overwrite
	$(BIN)/angtri triangulate data_fixtures/multiview_pinhole/poses_bounds.npy -o $(OUT)/triangulate_llff --overwrite
	$(BIN)/angtri triangulate data_fixtures/multiview_pinhole/cameras_sphere.npz --normalised -o $(OUT)/triangulate_neus --overwrite
	@echo "retriangulate outputs: $(OUT)/pinhole $(OUT)/fisheye $(OUT)/equirect (points.ply, sparse/, report.json, report.html)"
	@echo "pair outputs: $(OUT)/pair_fisheye $(OUT)/pair_equirect (points.ply, report.json, report.html)"
	@echo "triangulate outputs: $(OUT)/triangulate_fisheye $(OUT)/triangulate_equirect (sparse/, points.ply, report.json, report.html)"
	@echo "  and from nerfstudio's transforms.json: $(OUT)/triangulate_nerfstudio (also sparse_pc.ply, transforms.json)"
	@echo "  from LLFF's poses_bounds.npy: $(OUT)/triangulate_llff; from NeuS's cameras_sphere.npz: $(OUT)/triangulate_neus (also points_normalised.ply)"

bench: install
	$(BIN)/python benchmarks/bench_kernels.py
	$(BIN)/python benchmarks/bench_retriangulate.py
	$(BIN)/python benchmarks/bench_pair.py
	$(BIN)/python benchmarks/bench_triangulate.py
	$(BIN)/python benchmarks/bench_triangulate.py --proxy street --proxy rig --proxy rig640 --proxy ring \
		--scene street --scene rig --scene ring

fixtures: install
	$(BIN)/python data_fixtures/make_fixtures.py

clean:
	rm -rf $(VENV) $(OUT) *.egg-info
