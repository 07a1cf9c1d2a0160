# mtc -- MTC-RCNN experiment framework. `make train` and `make test` each set themselves up.
PYTHON ?= python3
STAMP := .make/install.stamp
SYNTH_ROOT ?= data/synthetic/sunrgbd_trainval
OUTPUT ?= outputs/data_preview

.PHONY: install train data test test-slow test-all bench bench-all clean help

help:
	@echo "make train      the main job: mtc-train on synthetic data (generated on first use), then the evaluation table"
	@echo "make data       synthesise + cache + check the synthetic data, write previews"
	@echo "make test       the test suite, 2 workers (under 10 minutes on a 2-core CPU; TEST_WORKERS=1: one process)"
	@echo "make test-slow  the slow tests only"
	@echo "make bench      the cascades' training / inference scenes/s, per-stage split, loader vs step (~1 min)"
	@echo "make bench-all  every scripts/bench_*.py: also the component benchmarks (~11 min)"
	@echo "make install    system library + editable install with the dev extras"

# The stamp saves a reinstall on every call, but only while this checkout is the `mtc` that
# $(PYTHON) imports: another clone's `pip install -e` re-points it, and then we install again.
install: $(STAMP)
	@$(PYTHON) -c "import mtc, pathlib, sys; sys.exit(pathlib.Path(mtc.__file__).resolve().parent != pathlib.Path('src/mtc').resolve())" 2>/dev/null \
		|| { echo "mtc is not installed from this checkout: installing"; $(PYTHON) -m pip install -q -e ".[dev]"; }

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

# The main job: mtc-train with the default configuration (conf/train.yaml) -- synthetic data generated
# on first use, the full cascade 2d3d2d3d (its Painter first) on the laptop recipe, then the
# evaluation table. Extra Hydra overrides go in ARGS, e.g. `make train ARGS="trainer.max_epochs=5"`.
train: install
	mtc-train $(ARGS)

# Look at the data: synthesise (once), cache, validate every scene, write previews.
data: install
	mtc-data synth $(SYNTH_ROOT) --train 200 --val 50 --seed 0 --reuse
	mtc-data cache $(SYNTH_ROOT)
	mtc-data check $(SYNTH_ROOT)
	@for id in 1 2 3; do mtc-data preview $(SYNTH_ROOT) $$id --out $(OUTPUT)/preview_$$id.png || exit 1; done
	@echo "previews in $(OUTPUT)/"

# Two pytest-xdist workers, one torch thread each (tests/conftest.py), a test file per worker so that a
# module's trained fixtures are built once: 6 min 26-29 s against 11 min 40-49 s for one process of two
# threads on 2026-12-22's 2-core Zen 1 VM (3 min 25 s on that day's Zen 3). TEST_WORKERS=1 runs them
# in one process.
TEST_WORKERS ?= 2
PYTEST := $(PYTHON) -m pytest -q $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile)

test: install
	$(PYTEST)

test-slow: install
	$(PYTEST) -m slow

test-all: install
	$(PYTEST) -m "slow or not slow"

# The figures of issue 8 (docs/benchmarks.md): every cascade's training and inference rate with its
# per-stage split, then the data loader against the training step. bench-all adds the components'
# benchmarks (ops, fusion map, Refiner, evaluation, data, synthesis), each against its baseline.
BENCH_MAIN := scripts/bench_cascade.py scripts/bench_loader.py

bench: install
	@for script in $(BENCH_MAIN); do echo "== $$script"; $(PYTHON) $$script || exit 1; done

bench-all: install
	@for script in $(BENCH_MAIN) $(filter-out $(BENCH_MAIN),$(wildcard scripts/bench_*.py)); do \
		echo "== $$script"; $(PYTHON) $$script || exit 1; done

clean:
	rm -rf .make build src/*.egg-info .pytest_cache
