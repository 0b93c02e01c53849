# gift developer entry points. Everything installs into .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install colmap test test-slow lint format demo bench data train clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install torch==2.13.0 'dask[distributed]==2026.8.0'
	$(BIN)/pip install -e '.[dev,cluster]'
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

test: install colmap lint
	$(BIN)/python -m pytest -q -rs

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

bench: install data
	$(BIN)/python benchmarks/speed.py
	$(BIN)/python benchmarks/train_speed.py
	$(BIN)/python benchmarks/quality.py
	$(BIN)/python benchmarks/scale_identity.py
	$(BIN)/python benchmarks/dog_geometry.py
	$(BIN)/python benchmarks/cluster.py

clean:
	rm -rf $(VENV) results build dist

# Training/validation images: Debian's wallpaper packages, unpacked into data/ (ignored).
WALLPAPER_PKGS := gnome-backgrounds mate-backgrounds plasma-workspace-wallpapers ukui-wallpapers
data: data/.stamp

data/.stamp:
	mkdir -p data/debs data/wallpapers
	apt-get update -qq || true
	cd data/debs && apt-get download $(WALLPAPER_PKGS)
	for f in data/debs/*.deb; do dpkg -x "$$f" data/wallpapers; done
	touch $@

# The shipped weights: `make train` reruns the recipe of docs/model.md exactly (stage 1
# with the reference's raster mining, stage 2 and vcnn with random violators).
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
	$(TRAIN) --model gift-r --stage2-steps 400 --val-every 200 --mining random --motion authors \
		--stage1-from runs/gift/stage1-extractor.pt -o weights/gift-r.pt --run-dir runs/gift-r2
	$(TRAIN) --model vcnn --stage2-steps 1600 --val-every 1100 --mining random --motion wide-half \
		-o weights/vcnn.pt --run-dir runs/vcnn-w
