#!/usr/bin/env bash
# Mutation testing of the model layer with mutmut (https://github.com/boxed/mutmut).
#
#   pip install -e .[mutation]
#   scripts/mutation_test.sh            # a sample of 60 mutants per module (seed 0), ~10 min
#   N=0 scripts/mutation_test.sh        # every mutant (about 3400; over an hour on 2 cores)
#   N=100 SEED=1 scripts/mutation_test.sh
#   RUN=0 scripts/mutation_test.sh      # only the summary of the last run's results (same sample)
#
# The modules and the test command are configured in pyproject.toml ([tool.mutmut]): basis,
# scaling, orientation, conditioning, em and metrics are mutated; each mutant runs the tests of
# tests/model that execute the mutated function (pytest -x), and a mutant is killed when one of
# them fails (or times out). mutmut writes its copy to ./mutants (git-ignored); the working tree
# is not modified. Prints the score per module and the surviving mutants; `mutmut show NAME`
# prints the diff of one. Not part of CI (minutes).
#
# The package is installed in editable mode from another checkout in some setups, and mutmut
# removes the project root from sys.path; the mutated copy is therefore put first on the path
# through a link in a temporary directory.
set -euo pipefail
cd "$(dirname "$0")/.."
N=${N:-60}
SEED=${SEED:-0}
RUN=${RUN:-1}
link=$(mktemp -d)
trap 'rm -rf "$link"' EXIT
ln -s "$PWD/mutants/tacpromp_torch" "$link/tacpromp_torch"
export PYTHONPATH="$link" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
modules="basis scaling orientation conditioning em metrics"

if [ "$N" = 0 ]; then
    [ "$RUN" = 0 ] || nice -n 10 mutmut run || true
else
    # generate the mutants (a pattern that selects none), then sample N names per module
    [ "$RUN" = 0 ] || nice -n 10 mutmut run "tacpromp_torch.none_*" >/dev/null 2>&1 || true
    names=$(mutmut results --all true 2>/dev/null | python -c "
import random, sys
names = [line.split(':')[0].strip() for line in sys.stdin if '__mutmut_' in line]
rng = random.Random($SEED)
for module in '$modules'.split():
    mine = sorted(n for n in names if n.startswith(f'tacpromp_torch.{module}.'))
    print('\n'.join(sorted(rng.sample(mine, min($N, len(mine))))))
")
    # shellcheck disable=SC2086
    [ "$RUN" = 0 ] || nice -n 10 mutmut run $names >/dev/null || true
    sampled="$names"
fi

mutmut results --all true 2>/dev/null | python -c "
import sys
sampled = set('''${sampled:-}'''.split())
rows = [line.strip().rsplit(': ', 1) for line in sys.stdin if '__mutmut_' in line]
rows = [(n, s) for n, s in rows if not sampled or n in sampled]
print(f\"{'module':14s} killed / checked  score   (survived, no tests, timeout, other)\")
for module in '$modules'.split():
    mine = [s for n, s in rows if n.startswith(f'tacpromp_torch.{module}.')]
    checked = [s for s in mine if s != 'not checked']
    dead = sum(s in ('killed', 'timeout') for s in checked)
    survived = [s for s in checked if s == 'survived']
    notests = [s for s in checked if s == 'no tests']
    other = len(checked) - dead - len(survived) - len(notests)
    score = 100 * dead / max(1, len(checked))
    print(f'{module:14s} {dead:6d} / {len(checked):<7d} {score:5.1f} %  '
          f'({len(survived)}, {len(notests)}, {sum(s == \"timeout\" for s in checked)}, {other})')
print()
for n, s in rows:
    if s in ('survived', 'no tests'):
        print(f'{s}: {n}')
"
