# mtc -- MTC-RCNN experiment framework. `make train` and `make test` each set themselves up.
PYTHON ?= python3
STAMP := .make/install.stamp
SYNTH_ROOT ?= data/synthetic/sunrgbd_trainval
OUTPUT ?= outputs/make_train

.PHONY: install train test test-slow test-all bench data clean help

help:
	@echo "make train      the main job (synthetic data on first use, then the best pipeline that exists)"
	@echo "make test       the test suite (under 10 minutes on a 2-core CPU)"
	@echo "make test-slow  the slow tests only"
	@echo "make bench      benchmarks that print figures"
	@echo "make install    system library + editable install with the dev extras"

install: $(STAMP)

# open3d needs the system library libusb-1.0: install it with apt-get when we are root, else say what to do.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			echo "installing libusb-1.0 (needed by open3d)"; \
			(apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
			 (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)) || exit 1; \
		else \
			echo "error: open3d needs the system library libusb-1.0. Install it, e.g." >&2; \
			echo "  sudo apt-get install libusb-1.0-0      (Debian/Ubuntu)" >&2; \
			echo "  sudo dnf install libusbx               (Fedora/RHEL)" >&2; \
			echo "  brew install libusb                    (macOS)" >&2; \
			exit 1; \
		fi; \
	fi
	$(PYTHON) -m pip install -q -e ".[dev]"
	@mkdir -p $(dir $@) && touch $@

# Until the cascade lands, the main job is the data pipeline end to end: synthesise on first use,
# cache, validate every scene, and write previews to look at.
train: data
	mtc-data cache $(SYNTH_ROOT)
	mtc-data check $(SYNTH_ROOT)
	@for id in 1 2 3; do mtc-data preview $(SYNTH_ROOT) $$id --out $(OUTPUT)/preview_$$id.png || exit 1; done
	@echo "previews in $(OUTPUT)/"

data: install
	@test -f $(SYNTH_ROOT)/train_data_idx.txt || mtc-data synth $(SYNTH_ROOT) --train 200 --val 50 --seed 0

test: install
	$(PYTHON) -m pytest -q

test-slow: install
	$(PYTHON) -m pytest -q -m slow

test-all: install
	$(PYTHON) -m pytest -q -m "slow or not slow"

bench: install
	@for script in scripts/bench_*.py; do echo "== $$script"; $(PYTHON) $$script || exit 1; done

clean:
	rm -rf .make build src/*.egg-info .pytest_cache
