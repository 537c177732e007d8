# Sourced by dev/gpu_sweep.sh and dev/gpu_queue.sh: read_runs TAG parses RUNS, or the file RUNS_FILE where RUNS is
# unset or empty (e.g. dev/plans/scratch_ablation.runs), one run per line, "<name> <seed> [override ...]" (blank
# lines and lines starting with # skipped), into the array `lines`, and exits 2 with a one-line error (prefixed
# "TAG: ") on a missing file, an empty plan, a bad or repeated name, or a missing seed, before anything starts.
read_runs() {
  local tag=$1 line name seed
  local plan=${RUNS:-}
  if [ -z "$plan" ] && [ -n "${RUNS_FILE:-}" ]; then
    [ -f "$RUNS_FILE" ] || { echo "$tag: RUNS_FILE '$RUNS_FILE' not found"; exit 2; }
    plan=$(cat "$RUNS_FILE")
  fi
  mapfile -t lines < <(printf '%s\n' "$plan" | sed -e 's/^[[:space:]]*//' -e '/^$/d' -e '/^#/d')
  [ ${#lines[@]} -gt 0 ] || { echo "$tag: RUNS is empty (one run per line: <name> <seed> [override ...])"; exit 2; }
  declare -A seen
  for line in "${lines[@]}"; do
    read -r name seed _ <<< "$line"
    [[ $name =~ ^[A-Za-z0-9_.-]+$ ]] || { echo "$tag: bad run name '$name' in: $line"; exit 2; }
    [[ ${seed:-} =~ ^[0-9]+$ ]] || { echo "$tag: run '$name' needs a seed (an integer) after its name"; exit 2; }
    [ -z "${seen[$name]:-}" ] || { echo "$tag: run name '$name' given twice"; exit 2; }
    seen[$name]=1
  done
}
