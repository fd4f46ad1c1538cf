# FoldLoop: two commands on a fresh machine, `make demo` and `make test`.
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | sha256sum | cut -c1-12)
PYTHON ?= python3

.PHONY: demo test venv system-run system-test clean

# (re)create the virtualenv whenever pyproject.toml changes
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/pip install --quiet -e '.[test]'
	rm -f $(VENV)/.installed-* && touch $@

venv: $(STAMP)

# Debian packages: open3d needs libusb at import; browser tests drive Debian's chromium
system-run:
	scripts/apt-need libusb-1.0-0

system-test: system-run
	scripts/apt-need chromium

demo: venv system-run
	$(BIN)/foldloop db upgrade
	$(BIN)/foldloop users bootstrap
	$(BIN)/foldloop sim garments
	$(BIN)/foldloop status
	@echo
	@echo "Open http://127.0.0.1:5000/ and log in with one of the accounts above (Ctrl-C stops)."
	$(BIN)/foldloop web --host 127.0.0.1 --port 5000

test: venv system-test
	$(BIN)/pytest -q -ra

clean:
	rm -rf $(VENV) var
