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

# the whole system: store, accounts, garments, a tiny stage-1 checkpoint on the first run
# (a few minutes, reused afterwards), a running round, then web + one worker + the learner
DEMO_MIN_NEW ?= 10
# the learner's simulation check between trainings: 4 episodes a checkpoint keep its next training
# minutes away on one core (12, the default, are 24 episodes for a checkpoint and its parent); the
# check rolls back only beyond its paired noise, so a small one is less sensitive, not wrong
DEMO_EVAL_EPISODES ?= 4
demo: venv system-run
	$(BIN)/foldloop db upgrade
	$(BIN)/foldloop users bootstrap
	$(BIN)/foldloop sim garments
	@echo
	@echo "The first run pretrains a tiny checkpoint (a few minutes). Then open http://127.0.0.1:5000/ as the"
	@echo "annotator above: samples arrive within a minute, and $(DEMO_MIN_NEW) answers make the learner publish"
	@echo "a new checkpoint that the worker's next episode uses. Ctrl-C stops everything."
	$(BIN)/foldloop up --prepare --workers 1 --learner-args "--min-new $(DEMO_MIN_NEW) --eval-episodes $(DEMO_EVAL_EPISODES)"

test: venv system-test
	$(BIN)/pytest -q -ra

clean:
	rm -rf $(VENV) var
