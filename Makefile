# The two commands of the README.  Both set up a virtualenv first.
VENV ?= .venv
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/caristudy demo

test: setup
	bash scripts/run_tests.sh

bench: setup
	@for b in benchmarks/*.py; do echo "== $$b"; $(VENV)/bin/python -P $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache
