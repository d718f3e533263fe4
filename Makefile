# The two commands of the README: `make demo` (live node graph over the bundled bag) and `make test`.
SHELL := /bin/bash
ENV := . .venv/lapnav-env.sh
OUT ?= out/demo
BAG ?= bags/sample_sim

.PHONY: setup demo test test-unit lint bench clean
setup:
	@bash scripts/setup.sh

# a live viewer beside the demo's graph (same ROS domain) records what it showed: $(OUT)/view.rrd (docs/viewer.md)
demo: setup
	@$(ENV) && mkdir -p $(dir $(OUT)) && rm -f $(OUT).view.rrd && { lapnav view --save $(OUT).view.rrd > $(OUT).view.log 2>&1 & VIEW=$$!; } && \
	  lapnav run-bag $(BAG) -o $(OUT) --live --realtime; rc=$$?; kill -TERM $$VIEW; wait $$VIEW; \
	  if [ -d $(OUT) ] && [ -s $(OUT).view.rrd ]; then mv $(OUT).view.rrd $(OUT)/view.rrd; mv $(OUT).view.log $(OUT)/logs/viewer.log 2>/dev/null || mv $(OUT).view.log $(OUT)/view.log; fi; exit $$rc

test: setup
	@$(ENV) && python -m pytest -q

# the ROS-free tier (pytest.ini): no rclpy, no node, no DDS
test-unit: setup
	@$(ENV) && python -m pytest -q -m "not ros"

# ruff (config: ruff.toml): lint and formatting check of the whole repository
lint: setup
	@$(ENV) && ruff check . && ruff format --check .

# Open3D (the fusion baseline) needs libusb at import time
bench: setup
	@dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	@$(ENV) && python -m pip install -q -r requirements-bench.txt -c constraints.txt && python bench/run_all.py

clean:
	rm -rf build out .ros
