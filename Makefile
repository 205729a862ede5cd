# Every target creates .venv itself, so a fresh clone needs nothing but `make test` / `make demo`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
NOPG   := $(VENV)/bin/nopg
STAMP  := $(VENV)/.installed
DEMO   := demo-out

PEERS  := .venv-peers

.PHONY: install test test-fast lint demo bench bench-quick bench-peers bench-backends peers-venv clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

test: install
	SDL_VIDEODRIVER=dummy SDL_AUDIODRIVER=dummy $(PY) -m pytest -ra

test-fast: install
	SDL_VIDEODRIVER=dummy SDL_AUDIODRIVER=dummy $(PY) -m pytest -ra -m "not slow and not xvfb"

lint: install
	$(VENV)/bin/ruff check nopg_cli tests benchmarks
	$(VENV)/bin/ruff format --check nopg_cli tests benchmarks
	$(VENV)/bin/mypy nopg_cli benchmarks

# The main job end to end on the built-in default: scripted mountaincar demonstrations,
# their summary, a NOPG-D policy fitted on them, its evaluation (out.rrd, PNG maps) and its
# TorchScript export.
demo: install
	mkdir -p $(DEMO)
	SDL_VIDEODRIVER=dummy $(NOPG) record mountaincar --source script --episodes 4 --seed 0 \
		--out $(DEMO)/mountaincar.npz --force
	$(NOPG) info $(DEMO)/mountaincar.npz
	$(NOPG) fit $(DEMO)/mountaincar.npz --out $(DEMO)/mountaincar.pt --force --seed 0
	$(NOPG) eval $(DEMO)/mountaincar.pt --rrd out.rrd --png $(DEMO)/png --force
	$(NOPG) export $(DEMO)/mountaincar.pt --out $(DEMO)/mountaincar.ts.pt --force
	SDL_VIDEODRIVER=dummy $(NOPG) record mountaincar --source script --episodes 1 --seed 1 \
		--guide $(DEMO)/mountaincar.pt --out $(DEMO)/mountaincar-guided.npz --force
	$(NOPG) fit $(DEMO)/mountaincar.npz $(DEMO)/mountaincar-guided.npz --seed 0 \
		--refit $(DEMO)/mountaincar.pt --out $(DEMO)/mountaincar-refit.pt --force

# The thesis' experiments (benchmarks/results/*.md + PNGs, stitched into
# benchmarks/RESULTS.md): about two and a half hours on 2 cores (the cell reports 2.1 h on
# Ray, guided.py alone 76 minutes; benchmarks/results/backends.md). bench-quick is the smoke
# run. The cell benchmarks (experiment x size x seed) run on a local Ray with this machine's
# cores (BACKEND=pool: a process pool; RAY_ADDRESS=...: an existing cluster); SEEDS=10 gives the thesis' trial count. The timing
# benchmarks run alone, one at a time.
BACKEND ?= ray
SEEDS ?=
CELL_BENCHES := pendulum_grid random_data mountaincar trust guided
SOLO_BENCHES := lqr_gradient speed whole_fit solvers
bench: install
	for b in $(CELL_BENCHES); do SDL_VIDEODRIVER=dummy $(PY) -m benchmarks.$$b \
		--backend $(BACKEND) $(if $(SEEDS),--seeds $(SEEDS)) || exit 1; done
	for b in $(SOLO_BENCHES); do SDL_VIDEODRIVER=dummy $(PY) -m benchmarks.$$b || exit 1; done
	$(PY) -m benchmarks.speed --variant s --sizes 1000 3000 10000 30000 100000 \
		--out benchmarks/results/speed_s.md
	$(PY) -m benchmarks.results

# make bench's cell benchmarks run twice, serial and on a local Ray, timed and compared
# (benchmarks/results/backends.md); BENCHES=... picks some (all of them take hours).
BENCHES ?=
bench-backends: install
	SDL_VIDEODRIVER=dummy $(PY) -m benchmarks.backends $(if $(BENCHES),--benches $(BENCHES))
	$(PY) -m benchmarks.results

# d3rlpy pins gymnasium==1.0.0, so the peers benchmark has its own environment.
peers-venv: $(PEERS)/.installed

$(PEERS)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(PEERS)
	$(PEERS)/bin/python -m pip install --quiet --upgrade pip
	$(PEERS)/bin/python -m pip install --quiet -c constraints.txt -e . "d3rlpy==2.8.1" "gymnasium==1.0.0"
	touch $@

# Every finished cell is kept in CACHE (benchmarks.cells.CellCache; committed, since five
# seeds take longer than one session): a stopped run, or one with more SEEDS, computes only
# the cells it lacks. CACHE= runs every cell afresh; METHODS=NOPG-D,BC,... runs (and
# reports) only those.
CACHE ?= benchmarks/cache/peers
bench-peers: install peers-venv
	SDL_VIDEODRIVER=dummy $(PEERS)/bin/python -m benchmarks.peers $(if $(SEEDS),--seeds $(SEEDS)) \
		$(if $(CACHE),--cache $(CACHE)) $(if $(METHODS),--methods $(METHODS))
	$(PY) -m benchmarks.results

bench-quick: install
	mkdir -p $(DEMO)/bench
	for b in lqr_gradient pendulum_grid mountaincar; do SDL_VIDEODRIVER=dummy $(PY) -m \
		benchmarks.$$b --quick --out $(DEMO)/bench/$$b.md --plots $(DEMO)/bench || exit 1; done
	for t in pendulum cartpole; do SDL_VIDEODRIVER=dummy $(PY) -m benchmarks.random_data \
		--quick --task $$t --out $(DEMO)/bench/random_$$t.md --plots $(DEMO)/bench || exit 1; done
	SDL_VIDEODRIVER=dummy $(PY) -m benchmarks.trust --quick --out $(DEMO)/bench/trust.md
	$(PY) -m benchmarks.speed --quick --out $(DEMO)/bench/speed.md
	$(PY) -m benchmarks.whole_fit --quick --out $(DEMO)/bench/whole_fit.md
	$(PY) -m benchmarks.solvers --quick --out $(DEMO)/bench/solvers.md
	$(PY) -m benchmarks.results --results $(DEMO)/bench --out $(DEMO)/bench/RESULTS.md

clean:
	rm -rf $(VENV) $(PEERS) $(DEMO) .pytest_cache .mypy_cache .ruff_cache

# The C++ controller example (examples/cpp/policy_demo), built against the libtorch inside the
# venv's torch wheel; run it as `examples/cpp/build/policy_demo POLICY.ts.pt < observations`.
.PHONY: cpp-example
cpp-example: install
	$(MAKE) -C examples/cpp PYTHON=$(CURDIR)/$(PY)
