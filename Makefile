# Two entry points do all the set-up on a fresh Debian 12/13 machine:
#   make run    install what is missing, start the service (demo volume at /)
#   make test   install what is missing, run the whole test suite
# and one for several replicas behind the router (deploy/README.md):
#   make cluster   3 replicas + nginx on $(CLUSTER_LISTEN), foreground, Ctrl-C stops
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CLUSTER_LISTEN   ?= 127.0.0.1:8080
CLUSTER_REPLICAS ?= 3
CLUSTER_DATA     ?=
# Container images (deploy/README.md, "Container images"): the engine with its
# global options, options for both its build and run, a CA bundle for PyPI.
CONTAINER_ENGINE ?= podman
CONTAINER_ARGS   ?=
PIP_CERT_FILE    ?=

.PHONY: run test soak cluster image test-containers setup system-deps test-deps bench clean

system-deps:
	@deploy/install-system-deps.sh

test-deps:
	@deploy/install-system-deps.sh --browser --cluster --pacs

# -qq: pip's and setuptools' notices stay out of the way, errors are still shown
$(STAMP): pyproject.toml
	@echo "installing voxlight and its test tools into $(VENV) (errors only) ..."
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -qq --upgrade pip
	@$(PY) -m pip install -qq -e '.[test]'
	@touch $(STAMP)

setup: system-deps $(STAMP)

# the service's address is the last line it prints
run: setup
	@$(VENV)/bin/voxlight serve

test: setup test-deps
	$(PY) -m pytest -q -ra

cluster: setup
	@deploy/install-system-deps.sh --cluster
	$(PY) deploy/cluster.py --listen $(CLUSTER_LISTEN) --replicas $(CLUSTER_REPLICAS) \
	  $(if $(CLUSTER_DATA),--data-dir $(CLUSTER_DATA))

image:
	@deploy/install-system-deps.sh --containers
	ENGINE="$(CONTAINER_ENGINE)" ENGINE_ARGS="$(CONTAINER_ARGS)" PIP_CERT_FILE="$(PIP_CERT_FILE)" \
	  deploy/build-image.sh cpu nvidia

# The cluster test with the replicas in containers of voxlight:cpu (not part of `make test`).
test-containers: setup test-deps image
	CLUSTER_TEST_ARGS="--image voxlight:cpu --engine '$(CONTAINER_ENGINE)' \
	  $(foreach a,$(CONTAINER_ARGS),--run-arg=$(a))" $(PY) -m pytest -q -ra tests/test_cluster.py

# Not part of `make test`: 10 minutes of the load scenario with uploads, TF changes and
# deletes, then schemathesis with a large example budget; then 10 minutes of `make cluster`
# under the same load with hostile fake PACSes as sources (bench/soak.py, bench/soak_cluster.py;
# RELIABILITY.md). Both run, each prints its own verdict; the target fails if either did.
SOAK_MINUTES  ?= 10
SOAK_EXAMPLES ?= 200
soak: setup
	@$(PY) -m pip install -qq -e '.[bench]'
	@rc=0; \
	$(PY) bench/soak.py --minutes $(SOAK_MINUTES) --examples $(SOAK_EXAMPLES) || rc=1; \
	$(PY) bench/soak.py --cluster --minutes $(SOAK_MINUTES) || rc=1; \
	exit $$rc

bench: setup
	@$(PY) -m pip install -qq -e '.[bench]'
	$(PY) bench/run_quick.py

clean:
	rm -rf $(VENV) tests/artifacts
