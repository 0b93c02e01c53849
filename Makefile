# gift developer entry points. Everything installs into .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install colmap test test-slow lint format demo pictures bench data train clean

install: $(STAMP)

# pyproject.toml asks for version ranges; constraints.txt pins the exact versions used here.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -c constraints.txt torch
	$(BIN)/pip install -c constraints.txt -e '.[dev,cluster]'
	touch $(STAMP)

# Debian's COLMAP (3.8 on Debian 12) for the checks that run the real `colmap` on gift's
# databases (tests/test_colmap3.py). Installed with apt-get as root or with password-less
# sudo; where that fails the tests skip and say why, and `make test` goes on.
colmap:
	@command -v colmap >/dev/null || { \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO="sudo -n"; fi; \
		$$SUDO apt-get update -qq && \
		$$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends colmap \
		|| echo "make: could not install colmap; the tests that run it will be skipped"; }

# The tests run one torch thread each (tests/conftest.py), so one worker per core
# (pytest-xdist) uses the machine: about half the time of one worker on 2 cores.
test: install colmap lint
	$(BIN)/python -m pytest -q -rs --durations=10 -n auto --maxprocesses 4

test-slow: install
	$(BIN)/python -m pytest -q -m slow

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

demo: install
	$(BIN)/python benchmarks/demo.py

# The pictures of docs/img: gift viz of the default and SIFT on a real pair of OpenCV's
# sample photos (opencv-doc, unpacked into data/opencv, never into data/wallpapers: those
# photos are never trained on), upright and rolled, and the sweeps of every descriptor.
OPENCV_DATA := data/opencv/usr/share/doc/opencv-doc/examples/data
pictures: install data data/debs/opencv-doc.unpacked
	$(BIN)/python benchmarks/pictures.py --opencv-data $(OPENCV_DATA)

data/debs/opencv-doc.unpacked:
	mkdir -p data/debs data/opencv
	cd data/debs && { apt-get download opencv-doc || { apt-get update -qq && apt-get download opencv-doc; }; }
	dpkg -x "$$(ls data/debs/opencv-doc_*.deb | head -1)" data/opencv
	touch $@

# The real-photo benchmark needs the Strecha MVS sequences: STRECHA=PATH names their
# Benchmarking_Camera_Calibration_2008 folder (benchmarks/strecha.py says where to get it).
STRECHA ?=
bench: install data
	@if [ -n "$(STRECHA)" ]; then $(BIN)/python benchmarks/strecha.py --data "$(STRECHA)"; \
	else $(BIN)/python benchmarks/strecha.py --help | sed -n '/Data:/,/GitHub/p'; \
		echo "make bench: STRECHA=PATH not given; the real-photo benchmark is skipped"; fi
	$(BIN)/python benchmarks/speed.py
	$(BIN)/python benchmarks/train_speed.py
	$(BIN)/python benchmarks/quality.py
	$(BIN)/python benchmarks/posed_scenes.py
	$(BIN)/python benchmarks/scale_identity.py
	$(BIN)/python benchmarks/dog_geometry.py
	$(BIN)/python benchmarks/cluster.py

clean:
	rm -rf $(VENV) results build dist

# Training/validation images: Debian's wallpaper and photo packages, unpacked into data/
# (ignored), one stamp per package so that adding a package fetches only that one.
# lomiri-wallpapers-*: photographs (the other lomiri, sway, desktop-base and debian-edu
# artwork is flat graphics); python3-skimage: scikit-image's sample photographs.
WALLPAPER_PKGS := gnome-backgrounds mate-backgrounds plasma-workspace-wallpapers ukui-wallpapers \
	lomiri-wallpapers-16.04 lomiri-wallpapers-20.04 python3-skimage
data: $(WALLPAPER_PKGS:%=data/debs/%.unpacked)

data/debs/%.unpacked:
	mkdir -p data/debs data/wallpapers
	cd data/debs && { apt-get download $* || { apt-get update -qq && apt-get download $*; }; }
	dpkg -x "$$(ls data/debs/$*_*.deb | head -1)" data/wallpapers
	touch $@

# The shipped weights: `make train` reruns the recipe of docs/model.md exactly (stage 1
# with the reference's raster mining, stage 2 and vcnn with random violators; gift-xf's
# stage 2 on XFeat's frozen network, its group CNNs trained on their embedding alone;
# gift-xf-s takes them and distils its patch backbone).
# Interrupted runs resume from their checkpoints in runs/.
TRAIN = $(BIN)/gift train data/wallpapers --image-list data/train_images.txt \
	--val-dir results/train_val --batch-size 2 --width 320 --height 240 --num-points 256 \
	--stage1-steps 600 --resume

train: install data
	$(BIN)/python benchmarks/prepare_training.py
	$(TRAIN) --model gift --stage2-steps 0 --val-every 150 --mining last \
		-o runs/gift/stage1-only.pt --run-dir runs/gift
	$(TRAIN) --model gift --stage2-steps 1600 --val-every 400 --mining random --motion wide-half \
		--stage1-from runs/gift/stage1-extractor.pt -o weights/gift.pt --run-dir runs/gift-w
	$(TRAIN) --model gift-dw --stage2-steps 800 --val-every 200 --mining random --motion wide-half \
		--window-reference-size 2.0 --window-scale-step 0.7071 --window-depth 11 \
		--stage1-from runs/gift/stage1-extractor.pt -o weights/gift-dw.pt --run-dir runs/gift-dw
	$(TRAIN) --model gift-r --stage2-steps 800 --val-every 200 --mining random --motion wide-full \
		--stage1-from runs/gift/stage1-extractor.pt -o weights/gift-r.pt --run-dir runs/gift-r-wide
	$(TRAIN) --model gift-xf --stage2-steps 800 --val-every 200 --mining random --motion wide-half \
		--loss-on embedding -o weights/gift-xf.pt --run-dir runs/gift-xf
	$(TRAIN) --model gift-xf-s --stage2-from weights/gift-xf.pt --stage2-steps 0 \
		--distill-steps 3000 --distill-lr 1e-4 --val-every 500 \
		-o weights/gift-xf-s.pt --run-dir runs/gift-xf-s
	$(TRAIN) --model gift-xf-lite --stage2-steps 0 --distill-steps 2400 --distill-teacher-patch 64 \
		--distill-lr 1e-4 --val-every 400 -o weights/gift-xf-lite.pt --run-dir runs/gift-xf-lite
	$(TRAIN) --model vcnn --stage2-steps 1600 --val-every 1100 --mining random --motion wide-half \
		-o weights/vcnn.pt --run-dir runs/vcnn-w
