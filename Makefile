# FoldLoop: two commands on a fresh machine, `make demo` and `make test`.
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | sha256sum | cut -c1-12)
PYTHON ?= python3

.PHONY: demo test venv chromium clean

# (re)create the virtualenv whenever pyproject.toml changes
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/pip install --quiet -e '.[test]'
	rm -f $(VENV)/.installed-* && touch $@

venv: $(STAMP)

# Debian's chromium for the browser tests (no browser downloads on these machines)
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "browser tests need Debian's chromium: sudo apt-get install -y chromium" >&2; exit 1; fi; }

demo: venv
	$(BIN)/foldloop db upgrade
	$(BIN)/foldloop users bootstrap
	$(BIN)/foldloop status
	@echo
	@echo "Open http://127.0.0.1:5000/ and log in with one of the accounts above (Ctrl-C stops)."
	$(BIN)/foldloop web --host 127.0.0.1 --port 5000

test: venv chromium
	$(BIN)/pytest -q -ra

clean:
	rm -rf $(VENV) var
