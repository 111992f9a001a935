# rtcd: the two set-up commands of the README.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip

.PHONY: install install-test installed run run-demo test demo-assets calibrate-sim bench clean \
	dataset linear cnn cnn-faint report experiments

# torch first, pinned: this exact version installs a CPU build without a download
install:
	$(PIP) install torch==2.13.0
	$(PIP) install -e ".[bench,train,test]"

install-test: install

# install only when needed: no rtcd command, this Python cannot import the project from
# outside the checkout or imports another checkout's, or pyproject.toml changed since
# the last install from it (build/.installed names the Python it was made for)
installed:
	@command -v rtcd >/dev/null && (cd / && $(PYTHON) -c "import os, sys, rtc, models, onnxruntime; \
	here = os.path.realpath('$(CURDIR)') + os.sep; \
	sys.exit(not os.path.realpath(rtc.__file__).startswith(here) \
	         or open(here + 'build/.installed').read().strip() != sys.executable)") \
		2>/dev/null || rm -f build/.installed
	@$(MAKE) --no-print-directory -s build/.installed

build/.installed: pyproject.toml
	$(MAKE) --no-print-directory install
	@mkdir -p build && $(PYTHON) -c "import sys; print(sys.executable)" > $@

demo-assets: build/demo/assets.json

build/demo/assets.json:
	$(PYTHON) -m rtc.demo build/demo --modes 50 --frames 400

# the main job: MagAO-X with every hardware driver replaced by its simulated twin
run: installed calibrate-sim
	rtcd start --config configs/magaox.yaml --simulate

# the simulated twin's calibration (1.5-2.5 minutes here): m2c, linear model, tip-tilt matrix
calibrate-sim: build/sim/calibration.json

build/sim/calibration.json:
	rtcd calibrate --config configs/magaox.yaml --simulate --out build/sim

# a loop that needs no optics at all: replayed synthetic frames
run-demo: installed demo-assets
	rtcd start --config configs/demo.yaml

test: install-test
	$(PYTHON) -m pytest -q tests

bench:
	$(PYTHON) benchmarks/stream_latency.py
	$(PYTHON) benchmarks/loop_latency.py

# the reconstructors of models/shipped and their evaluation (README: how long each takes)
dataset: calibrate-sim
	rtcd dataset --config configs/magaox.yaml --simulate --out data/bench --frames 100000 --workers 2

linear:
	$(PYTHON) -m models.fit_linear --data data/bench --out runs/linear_i0.npz \
		--reference build/sim/reference.npy --n-train 8000
	$(PYTHON) -m models.compact linear runs/linear_i0.npz models/shipped/linear.npz
	$(PYTHON) -m models.fit_linear --data data/bench --out runs/linear_i8.npz \
		--reference build/sim/reference.npy --n-train 8000 --magnitude 8 --max-rms-nm 100

# train, refit the last layer in closed form on 9,500 pixels, quantise it to 4 bits with
# error compensation; run the loop with that file and record 36,000 closed-loop frames with
# the bench's truth; refit the layer again on both sets (the loop's frames at weight 0.25);
# fine-tune the U-net on both under that layer, frozen, and refit the layer once more; then
# a second round: that file's own loop, 36,000 frames labelled with the truth cleared of the
# pupil rim's islands of whole waves (which no frame shows), added to the fine-tune and refit
cnn:
	$(PYTHON) -m models.train --data data/bench --out runs/cnn --m2c build/sim/m2c.npy \
		--channels 8 16 32 64 64 --threads 2
	$(PYTHON) -m models.refit --data data/bench --init runs/cnn/model.pt --out runs/cnn_refit \
		--pixels 9500 --threads 2 --save-gram
	$(PYTHON) -m models.compact int4 runs/cnn_refit/model.onnx runs/cnn_refit/cnn_int4.onnx \
		--hessian runs/cnn_refit/gram.npy
	rtcd loop-dataset --config configs/magaox.yaml --out data/loop_cnn \
		--reconstructor runs/cnn_refit/cnn_int4.onnx --seed 200 --repeats 3 --frames 2000
	$(PYTHON) -m models.refit --data data/bench --data data/loop_cnn --weight 1 0.25 \
		--ridge 0.1 --init runs/cnn_refit/model.pt --out runs/cnn_loop --threads 2 --save-gram
	$(PYTHON) -m models.train --data data/bench --data data/loop_cnn --out runs/cnn_loop_ft \
		--init runs/cnn_loop/model.pt --freeze-last --dropout 0.1 0.1 0 --lr 3e-4 --epochs 2 \
		--threads 2
	$(PYTHON) -m models.refit --data data/bench --data data/loop_cnn --weight 1 0.25 \
		--ridge 0.1 --init runs/cnn_loop_ft/model.pt --out runs/cnn_loop_ft_refit --threads 2 \
		--save-gram
	$(PYTHON) -m models.compact int4 runs/cnn_loop_ft_refit/model.onnx \
		runs/cnn_loop_ft_refit/cnn_int4.onnx --hessian runs/cnn_loop_ft_refit/gram.npy
	rtcd loop-dataset --config configs/magaox.yaml --out data/loop_cnn2r --labels rim \
		--reconstructor runs/cnn_loop_ft_refit/cnn_int4.onnx --seed 400 --repeats 3 --frames 2000
	$(PYTHON) -m models.train --data data/bench --data data/loop_cnn --data data/loop_cnn2r \
		--out runs/cnn_dag2r --init runs/cnn_loop_ft_refit/model.pt --freeze-last \
		--dropout 0.1 0.1 0 --lr 3e-4 --epochs 2 --threads 2
	$(PYTHON) -m models.refit --data data/bench --data data/loop_cnn --data data/loop_cnn2r \
		--weight 1 0.125 0.125 --ridge 0.1 --init runs/cnn_dag2r/model.pt \
		--out runs/cnn_dag2r_refit --threads 2 --save-gram
	$(PYTHON) -m models.compact int4 runs/cnn_dag2r_refit/model.onnx models/shipped/cnn.onnx \
		--hessian runs/cnn_dag2r_refit/gram.npy

# the "faint" CNN: transfer learning from the CNN's float32 weights (before their refit) on
# magnitudes 0-10 (8.5 min an epoch here), its last layer refitted on noisy frames, 4 bits
cnn-faint:
	$(PYTHON) -m models.train --data data/bench --out runs/cnn_faint --init runs/cnn/model.pt \
		--magnitude-range 0 10 --lr 5e-4 --epochs 1 --threads 2
	$(PYTHON) -m models.refit --data data/bench --init runs/cnn_faint/model.pt \
		--out runs/cnn_faint_refit --magnitude-range 0 10 --threads 2 --save-gram
	$(PYTHON) -m models.compact int4 runs/cnn_faint_refit/model.onnx models/shipped/cnn_faint.onnx \
		--hessian runs/cnn_faint_refit/gram.npy

report:
	$(PYTHON) -m models.evaluate --data data/bench --cnn models/shipped/cnn.onnx \
		--linear models/shipped/linear.npz --cnn-faint models/shipped/cnn_faint.onnx \
		--linear-faint runs/linear_i8.npz --out models/report
	$(PYTHON) benchmarks/inference.py --cnn models/shipped/cnn.onnx --linear models/shipped/linear.npz

# the closed-loop grid of the paper's section 4 (benchmarks/closed_loop; about 20 s a run here)
experiments:
	rtcd experiment --config configs/magaox.yaml --out benchmarks/closed_loop --name nd2 \
		--reconstructor linear=models/shipped/linear.npz --reconstructor cnn=models/shipped/cnn.onnx \
		--repeats 5 --iterations 2000 --psf --resume
	rtcd experiment --config configs/magaox.yaml --out benchmarks/closed_loop --name nd5 --nd 5 \
		--reconstructor linear=models/shipped/linear.npz --reconstructor cnn=models/shipped/cnn.onnx \
		--wind 18 --repeats 3 --iterations 2000 --resume
	rtcd experiment --config configs/magaox.yaml --out benchmarks/closed_loop --name faint_i8 \
		--reconstructor cnn=models/shipped/cnn.onnx --reconstructor cnn_faint=models/shipped/cnn_faint.onnx \
		--wind 18 --repeats 3 --iterations 2000 --set camera.sim.magnitude=8 --resume

clean:
	rm -rf build .pytest_cache
