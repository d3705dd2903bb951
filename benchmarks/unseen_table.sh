#!/usr/bin/env bash
# Accuracy on scenarios nobody tuned for: generated scenarios (COUNT per team size of 2, 3 and 4
# cars) and the paper's four cases, with feedback and motion capture, TRIALS seeds each, in
# process (benchmarks/bench_accuracy.py: the fleet's own mission, car agents, pose sensor and pose
# filters, stepped in one process), nominal and the variants: car 0's speed gain 0.7 and 1.3,
# the bumpers' friction x0.5.
#
#   bash benchmarks/unseen_table.sh [OUT [COUNT [TRIALS [JOBS]]]]
#
# OUT defaults to runs/unseen-table; every variant appends to its own csv as trials end, so an
# interrupted run goes on where it stopped. OUT/<variant>-generated.md and OUT/<variant>-paper.md
# hold each variant's tables (bench_accuracy --from-csv of the csv of the same name);
# docs/results.md ("Accuracy on scenarios nobody tuned for") gives what it measured. The same
# scenarios through the fleet: carpush bench --scenarios OUT/scenarios --feedback.
set -euo pipefail

out=${1:-runs/unseen-table}
count=${2:-20}
trials=${3:-5}
jobs=${4:-2}
py=${PYTHON:-.venv/bin/python}

"$py" -m benchmarks.generate_scenarios --out "$out/scenarios" --cars 2,3,4 --count "$count"
bench=(nice -n 5 "$py" -m benchmarks.bench_accuracy --headroom 0.1 --seeds "$trials"
  --sensing mocap --jobs "$jobs")
paper=(scenarios/case1.toml scenarios/case2.toml scenarios/case3.toml scenarios/case4.toml)
for variant in nominal car0-slow car0-fast contact-half; do
  case $variant in
    nominal) flags=() ;;
    car0-slow) flags=(--speed-scale 0.7) ;;
    car0-fast) flags=(--speed-scale 1.3) ;;
    contact-half) flags=(--mu-contact-scale 0.5) ;;
  esac
  for set in generated paper; do
    if [ $set = generated ]; then files=("$out/scenarios"); else files=("${paper[@]}"); fi
    "${bench[@]}" "${flags[@]}" --scenarios "${files[@]}" --csv "$out/$variant-$set.csv" \
      | tee -a "$out/$variant-$set.log"
    "$py" -m benchmarks.bench_accuracy --from-csv "$out/$variant-$set.csv" >"$out/$variant-$set.md"
  done
done
