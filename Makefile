# gift developer entry points. Everything installs into .venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-slow lint format demo bench data clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install torch==2.13.0
	$(BIN)/pip install -e '.[dev]'
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest -q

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
	$(BIN)/python benchmarks/quality.py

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
