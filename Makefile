# Two set-up commands: `make demo` and `make test`. `make install` is their shared, idempotent first step.
VENV    ?= .venv
PY      := $(VENV)/bin/python
PIP     := $(VENV)/bin/pip
STAMP   := $(VENV)/.g2sr-installed
# The CPU build that lies on this machine's disk (pip finds it there first). Elsewhere PyPI's Linux torch is
# the CUDA build; for the CPU one: make install TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH   ?= torch==2.13.0
TORCH_INDEX ?=
# Shared libraries that Open3D's wheel loads from the system, as library:Debian package
SYSTEM_LIBS := libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1 libX11.so.6:libx11-6 \
               libudev.so.1:libudev1 libidn2.so.0:libidn2-0
LDCONFIG := $(shell command -v ldconfig 2>/dev/null || echo /sbin/ldconfig)

.PHONY: install demo test bench clean-venv

install: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml Makefile
	@missing=""; \
	for pair in $(SYSTEM_LIBS); do \
	  $(LDCONFIG) -p 2>/dev/null | grep -qF "$${pair%%:*} " || missing="$$missing $${pair#*:}"; \
	done; \
	[ -x $(PY) ] || python3 -c "import ensurepip" 2>/dev/null || missing="$$missing python3-venv"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing$$missing (system packages that Open3D or the venv need)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else \
	    echo "missing system packages: run 'sudo apt-get install -y$$missing'" >&2; exit 1; \
	  fi; \
	fi
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade "pip>=23"
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q "$(TORCH)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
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
