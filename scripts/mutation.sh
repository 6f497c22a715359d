#!/usr/bin/env bash
# Mutation testing of one module with the tests that are meant to catch its bugs (mutmut 3).
#
#   scripts/mutation.sh twin/passive.py          # run, then list the surviving mutants
#   scripts/mutation.sh twin/passive.py --show   # also print each survivor's diff
#   scripts/mutation.sh twin/friction.py --min-score 90   # exit 1 below 90 % (CI)
#
# The tracked tree is copied to a scratch directory (the worktree is never mutated) and
# [tool.mutmut] of pyproject.toml is narrowed to MODULE and its test files (the table below);
# tests marked ``slow`` (whole-model oracles, minutes per run) are left to the suite, except
# for the modules whose own test files are slow-marked (scaling, store, deps: fitted
# devices, a database, a served app), where those files are the point and run whole.
# Prints "MODULE killed K/T (score %) survivors N" as the last line (a timeout counts as
# killed, as in mutmut's own score); exit status 0, or 1 under --min-score.
set -euo pipefail
# (the whole script is one function: bash parses it before running, so editing this file
# while a run is under way cannot derail that run)
main() {
cd "$(dirname "$0")/.."
module="${1:?usage: scripts/mutation.sh MODULE [--show]   (e.g. twin/passive.py)}"
show="" min_score="" select="" markers="not slow"
shift
while [ $# -gt 0 ]; do
    case "$1" in
        --show) show="--show" ;;
        --min-score) min_score="${2:?--min-score needs a percentage}"; shift ;;
        *) echo "mutation.sh: unknown option $1" >&2; exit 2 ;;
    esac
    shift
done
case "$module" in
    twin/passive.py) tests="tests/test_passive.py tests/test_load_laws.py tests/test_constants.py" ;;
    twin/friction.py) tests="tests/test_friction.py tests/test_load_laws.py" ;;
    twin/contact.py) tests="tests/test_contact.py tests/test_load_laws.py" ;;
    patients/literature.py) tests="tests/test_constants.py tests/test_patients_model.py" ;;
    patients/scaling.py)
        tests="tests/test_constants.py tests/test_patients_scaling.py tests/test_scaling_reach.py"
        markers="" ;;
    patients/store.py)  # the multi-process and SIGKILL tests take seconds each: left out
        tests="tests/test_patients_store.py"
        select="not processes and not sigkill and not two_threads" markers="" ;;
    app/api/deps.py)
        tests="tests/test_auth_deps.py tests/test_api_errors.py tests/security/test_lifecycle.py"
        tests="$tests tests/security/test_roles_audit.py" markers="" ;;
    *) echo "mutation.sh: no test selection for $module; known: twin/passive.py twin/friction.py" \
            "twin/contact.py patients/literature.py patients/scaling.py patients/store.py" \
            "app/api/deps.py" >&2; exit 2 ;;
esac
existing=""
for file in $tests; do [ -f "$file" ] && existing="$existing $file"; done
tests="$existing"
[ -f "$module" ] || { echo "mutation.sh: $module does not exist" >&2; exit 2; }
venv="$(cd .venv && pwd -P)"
scratch="$(mktemp -d "${TMPDIR:-/tmp}/exotwin-mutation.XXXXXX")"
trap 'rm -rf "$scratch"' EXIT
git ls-files -co --exclude-standard | grep -v '^\.venv' | tar -cf - -T - | tar -xf - -C "$scratch"
ln -s "$venv" "$scratch/.venv"
cd "$scratch"
"$venv/bin/python" - "$module" "$select" "$markers" $tests <<'PY'
import re
import sys
from pathlib import Path

module, select, markers, tests = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
if select:
    tests += ["-k", select]
path = Path("pyproject.toml")
text = path.read_text()
package = module.split("/")[0] + "/"
others = [p + "/" for p in ("twin", "patients", "app", "urdf", "static") if p + "/" != package]
section = (
    "[tool.mutmut]\n"
    f"source_paths = [{package!r}]\n"
    f"only_mutate = [{module!r}]\n"
    f"also_copy = {others!r}\n"
    f"pytest_add_cli_args_test_selection = {tests!r}\n"
    f"pytest_add_cli_args = {['-x', '-q', '-p', 'no:cacheprovider', *(['-m', markers] if markers else [])]!r}\n"
).replace("'", '"')
if "[tool.mutmut]" in text:
    text = re.sub(r"\[tool\.mutmut\]\n(?:[^\[].*\n|\n)*", section + "\n", text)
else:
    text += "\n" + section
path.write_text(text)
PY
unset PYTHONPATH  # mutmut puts mutants/ first on sys.path; a worktree path would shadow it
"$venv/bin/mutmut" run >mutmut.log 2>&1 || { tail -n 40 mutmut.log >&2; exit 1; }
"$venv/bin/mutmut" results --all true >results.txt 2>&1 || true
total=$(grep -c ': ' results.txt || true)
# a mutant that makes the tests hang (timeout) is detected too, as mutmut counts it
killed=$(grep -cE ': (killed|timeout)' results.txt || true)
survivors=$(grep -vE ': (killed|timeout)' results.txt | grep ': ' || true)
echo "$survivors"
if [ "$show" = "--show" ] && [ -n "$survivors" ]; then
    for name in $(echo "$survivors" | cut -d: -f1); do "$venv/bin/mutmut" show "$name"; done
fi
n_surv=$(echo -n "$survivors" | grep -c ': ' || true)
score=$(awk -v k="$killed" -v t="$total" 'BEGIN { printf "%.1f", t ? 100 * k / t : 0 }')
echo "$module killed $killed/$total ($score %) survivors $n_surv"
if [ -n "$min_score" ] && awk -v s="$score" -v m="$min_score" 'BEGIN { exit !(s < m) }'; then
    echo "mutation.sh: score $score % is below $min_score %" >&2
    exit 1
fi
}

main "$@"
exit $?
