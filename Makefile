# Two set-up commands: `make demo` and `make test`. `make install` is their shared, idempotent first step.
VENV    ?= .venv
PY      := $(VENV)/bin/python
PIP     := $(VENV)/bin/pip
STAMP   := $(VENV)/.g2sr-installed
# The CPU build that lies on this machine's disk; GPU users: see README ("CUDA").
TORCH   ?= torch==2.13.0

.PHONY: install demo test bench clean-venv

install: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml Makefile
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (needed by Open3D)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	  else \
	    echo "Open3D needs the system library libusb-1.0-0: run 'sudo apt-get install -y libusb-1.0-0'" >&2; exit 1; \
	  fi; \
	fi
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade "pip>=23"
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q "$(TORCH)"
	$(PIP) install -q -e ".[ros,test]"
	@touch $(STAMP)

demo: install
	$(PY) -m g2sr_ros.demo

test: install
	$(PY) -m pytest -q tests

bench: install
	$(VENV)/bin/g2sr-bench --views 2 --width 512 --height 384 --device cpu

clean-venv:
	rm -rf $(VENV)
