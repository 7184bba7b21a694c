#!/bin/bash
# sample_batches A/B: two-actor state runs of 80,000 env steps at the default 16 samples per
# insert, K batches per sample request, alternating K so that a drifting machine hits both
# settings alike. Prints one line per run; run directories go under $OUT (default ./ab-runs).
# Usage: benchmarks/sample_batches_ab.sh [K_A K_B [ROUNDS]]   (default 1 4 2)
set -euo pipefail
ka=${1:-1}; kb=${2:-4}; rounds=${3:-2}
out=${OUT:-ab-runs}; mkdir -p "$out"
for rep in $(seq 1 "$rounds"); do for algo in noisy dqn; do for k in "$ka" "$kb"; do
  d="$out/${algo}_k${k}_r${rep}"; rm -rf "$d"
  apex-pong train --algo "$algo" --num-actors 2 --obs state --env-steps 80000 --sample-batches "$k" \
    --run-dir "$d" --metrics-port 0 --no-progress --eval-episodes 5 --json > "$d.json" 2> "$d.err"
  python3 - "$d.json" "$algo" "$k" "$rep" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{sys.argv[2]} K={sys.argv[3]} round {sys.argv[4]}: wall {s['wall_time_s']:.1f} s, "
      f"{s['env_steps_per_s']:.0f} env steps/s, learner busy {s['learner']['busy_fraction']:.3f}, "
      f"actor 0 throttled {s['actors']['0']['throttled_share']:.2f}, greedy {s['eval']['mean_reward']:+.1f}")
PY
done; done; done
