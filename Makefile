# Every target installs into .venv by itself when needed, so each works on a fresh clone.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
TASKS   := $(wildcard tasks/*.yaml)

.PHONY: all install test test-slow test-all lint bench verify golden reproduce clean

all: test

$(STAMP): pyproject.toml Makefile
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,dask,urdf,report]'
	touch $(STAMP)

install: $(STAMP)

# make test: every test but the slow tier, on both cores (pytest-xdist; 7 min 38 s on 2
# cores).  make test-slow: the slow tier, end to end (one campaign task per family, the five
# cases of issue #8 through bb run, kill -9 stress; 15 min 5 s).  CI runs both.
XDIST ?= -n 2 --dist worksteal
test: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) -m slow

test-all: test test-slow

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run --out results
	$(BIN)/python benchmarks/report.py --runs runs --out results/report.md

# the randomised campaign: >= 200 generated tasks (6 families), each bb run + certificate +
# multi-start, judged (about 8 h on 2 cores). The campaign of record is committed:
# benchmarks/verify.json and verify.md are rewritten after every task, and `make verify`
# goes on from them (tasks judged there are kept, each row names its commit; time-outs run
# again). `make verify VERIFY_OUT=results` starts a campaign of your own from nothing.
VERIFY_OUT  ?= benchmarks
VERIFY_ARGS ?=
verify: $(STAMP)
	$(BIN)/python -m benchmarks.verify --per-family 34 --out $(VERIFY_OUT) \
	  $$(test -f $(VERIFY_OUT)/verify.json && echo --resume $(VERIFY_OUT)/verify.json) $(VERIFY_ARGS)

# did a code change change a result? every figure of the shipped tasks but the timings,
# against benchmarks/golden.json (about 5 min)
golden: $(STAMP)
	$(BIN)/python -m benchmarks.golden

reproduce: $(STAMP)
	@mkdir -p results
	@for t in $(TASKS); do echo "== $$t"; n=$$(basename $$t .yaml); \
	  $(BIN)/bb run $$t --certify && $(BIN)/bb multistart runs/$$n --starts 100 && \
	  $(BIN)/bb dp runs/$$n --steps 50 --phi 1440 && $(BIN)/bb plot runs/$$n && \
	  $(BIN)/bb compare runs/$$n || exit 1; done
	@# the paper's comparison on the general task: 1000 starts (100 ran above), and the
	@# figures that draw the multi-start's best drawn again with it
	$(BIN)/bb multistart runs/general --starts 1000 > /dev/null
	$(BIN)/bb plot runs/general --figure arm --figure cost-rate --figure solution-space \
	  --figure animation > /dev/null
	@# how the DP's cost moves with its grid (Task 1: bb's optimum is 0.04406)
	@for g in "25 180" "25 720" "100 360" "100 1440"; do set -- $$g; \
	  $(BIN)/bb dp runs/task1 --steps $$1 --phi $$2 > /dev/null || exit 1; done
	$(BIN)/bb compare runs/general
	$(BIN)/python benchmarks/report.py --runs runs --out results/report.md

clean:
	rm -rf runs results .pytest_cache
