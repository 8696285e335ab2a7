PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	@# a bare Debian python3 lacks venv/ensurepip: install them from Debian's packages
	python3 -c "import ensurepip, venv" 2>/dev/null || (apt-get update -qq && apt-get install -y -qq python3-venv)
	@# the emoji world renders Noto's colour emoji font
	test -f /usr/share/fonts/truetype/noto/NotoColorEmoji.ttf || (apt-get update -qq && apt-get install -y -qq fonts-noto-color-emoji)
	@# the web gateway's end-to-end tests drive Debian's Chromium with Playwright
	test -x /usr/bin/chromium || (apt-get update -qq && apt-get install -y -qq chromium)
	@echo "setup: creating .venv"
	python3 -m venv .venv
	@echo "setup: installing the pinned dependencies (torch, faiss, zenoh, ...; about a minute)"
	$(PY) -m pip install --quiet --upgrade pip
	@# not quiet: pip's lines (Collecting ..., Installing ...) are the minute's progress
	$(PY) -m pip install -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)
	@echo "setup: done"

demo: setup
	.venv/bin/opal demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) bench/turn_latency.py

clean:
	rm -rf .venv runs .pytest_cache
