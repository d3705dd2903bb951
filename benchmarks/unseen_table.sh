#!/usr/bin/env bash
# Issue 20's acceptance table: generated scenarios (20 per team size of 2, 3 and 4 cars, plus the
# paper's four cases), with feedback and motion capture, 5 trials each, through the fleet
# (carpush bench), and the variants: one car's speed gain 0.7 and 1.3, contact friction x0.5.
#
#   bash benchmarks/unseen_table.sh [OUT [COUNT [TRIALS [JOBS]]]]
#
# OUT defaults to runs/unseen-table; every bench is resumable, so an interrupted run goes on where
# it stopped. Each OUT/<variant>/table.md is a table; docs/results.md ("Accuracy on scenarios
# nobody tuned for") says what was run of it and what it measured.
set -euo pipefail

out=${1:-runs/unseen-table}
count=${2:-20}
trials=${3:-5}
jobs=${4:-2}
py=${PYTHON:-.venv/bin/python}

"$py" -m benchmarks.generate_scenarios --out "$out/scenarios" --cars 2,3,4 --count "$count"
bench=("$py" -m services.cli bench --scenarios "$out/scenarios" --cases 1,2,3,4
  --trials "$trials" --feedback --jobs "$jobs")
nice -n 5 "${bench[@]}" --out "$out/nominal"
nice -n 5 "${bench[@]}" --out "$out/car0-slow" --speed-scale 0.7
nice -n 5 "${bench[@]}" --out "$out/car0-fast" --speed-scale 1.3
nice -n 5 "${bench[@]}" --out "$out/contact-half" --mu-contact-scale 0.5
