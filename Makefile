# The two commands of the README: `make demo` (the loopback sim demo) and `make test`.
# Each creates the virtual environment when it is missing, so a fresh clone needs nothing but Python >= 3.11.
# `make setup` adds the system tools the deployment tests use (CI runs it as root on a fresh machine);
# `make test-long` runs the long ones (the two-host fault matrix), which `make test` leaves out.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-long setup lint bench clean-venv

# command:Debian package. iproute2 makes the network namespaces of `biact up netns`, iptables drops the
# packets of its lossy link (no netem qdisc on CI's kernels), systemd-analyze verifies the generated units,
# openssl makes the TLS certificates. Installed only when missing and only as root with apt-get; otherwise
# it names what is missing, and the tests that need it skip and say why.
SYSTEM_TOOLS := ip:iproute2 iptables:iptables systemd-analyze:systemd openssl:openssl

$(STAMP): pyproject.toml constraints.txt common/_ndarray_fields.h common/_wirefast.c common/_dxlcrc.c services/arm_driver/control/_pairfast.c
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/biact demo

# Two workers, whole files each (a file's fixtures, e.g. one trained checkpoint, stay with its tests): most
# tests wait on real processes, sockets and 1 kHz loops, so two of them share two cores well.
# `make test TEST_JOBS=0` runs the suite in one process.
TEST_JOBS ?= 2

test: $(STAMP)
	$(BIN)/python -m pytest $(if $(filter 0,$(TEST_JOBS)),,-n $(TEST_JOBS) --dist loadfile)

test-long: $(STAMP)
	$(BIN)/python -m pytest -m long

setup: $(STAMP)
	@missing=""; for t in $(SYSTEM_TOOLS); do \
	  PATH="$$PATH:/usr/sbin:/sbin" command -v $${t%%:*} >/dev/null 2>&1 || missing="$$missing $${t##*:}"; \
	done; \
	if [ -z "$$missing" ]; then echo "setup: system tools present"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  echo "setup: installing$$missing"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  apt-get -qq update >/dev/null 2>&1 || true; \
	  apt-get -qq install -y --no-install-recommends $$missing >/dev/null 2>&1 \
	    || echo "setup: apt-get could not install$$missing (the tests that need them skip)"; \
	else echo "setup: missing$$missing (install as root; the tests that need them skip and say why)"; fi

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for b in codec zenoh loop control dxl arm-driver recorder policy e2e; do $(BIN)/biact bench $$b || exit 1; done

clean-venv:
	rm -rf $(VENV)
