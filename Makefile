# rtcd: the two set-up commands of the README.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip

.PHONY: install install-test run run-demo test demo-assets calibrate-sim bench clean

# torch first, pinned: this exact version installs a CPU build without a download
install:
	$(PIP) install torch==2.13.0
	$(PIP) install -e ".[bench,train,test]"

install-test: install

demo-assets: build/demo/assets.json

build/demo/assets.json:
	$(PYTHON) -m rtc.demo build/demo --modes 50 --frames 400

# the main job: MagAO-X with every hardware driver replaced by its simulated twin
run: install calibrate-sim
	rtcd start --config configs/magaox.yaml --simulate

# the simulated twin's calibration (about a minute): m2c, linear model, tip-tilt matrix
calibrate-sim: build/sim/calibration.json

build/sim/calibration.json:
	rtcd calibrate --config configs/magaox.yaml --simulate --out build/sim

# a loop that needs no optics at all: replayed synthetic frames
run-demo: install demo-assets
	rtcd start --config configs/demo.yaml

test: install-test
	$(PYTHON) -m pytest -q tests

bench:
	$(PYTHON) benchmarks/stream_latency.py
	$(PYTHON) benchmarks/loop_latency.py

clean:
	rm -rf build .pytest_cache
