PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

demo: setup
	.venv/bin/opal demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) bench/turn_latency.py

clean:
	rm -rf .venv runs .pytest_cache
