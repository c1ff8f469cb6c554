# Sourced by scripts/run and scripts/test: make .venv with btftorch, its dev extras and the
# Mitsuba oracle (tests/test_oracle.py; it skips where mitsuba is absent).
# Re-installs only when pyproject.toml or scripts/constraints.txt (the pinned versions the
# regression reference holds for) changed since the last install.
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.btftorch-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ scripts/constraints.txt -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[dev,oracle]" -c scripts/constraints.txt
  touch "$stamp"
fi
# torch's idle OpenMP workers must sleep, not spin: spinning makes small ops 10-100x slower
# on machines with few cores.
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
