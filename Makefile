# Two commands do all the set-up: `make demo` and `make test` (see README.md).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export HF_HUB_OFFLINE := 1
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: demo test lint typecheck pytest benchmark clean

$(STAMP): pyproject.toml constraints.txt scripts/install_mpc.sh plugins/lerobot_policy_eioc/pyproject.toml
	@test -x $(PY) || $$(scripts/find_python.sh) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=24"
	$(PY) -m pip install -q -c constraints.txt -e ".[all]"
	$(PY) -m pip install -q --no-deps -e plugins/lerobot_policy_eioc
	scripts/install_mpc.sh $(VENV)
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m recipes.quickstart

lint: $(STAMP)
	$(VENV)/bin/ruff check torch_eioc tests recipes plugins
	$(VENV)/bin/ruff format --check torch_eioc tests recipes plugins

typecheck: $(STAMP)
	$(VENV)/bin/mypy

pytest: $(STAMP)
	$(PY) -m pytest -q --nbmake tests notebooks

test: lint typecheck pytest

benchmark: $(STAMP)
	$(PY) -m recipes.benchmark

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
