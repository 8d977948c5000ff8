# Sourced by the one-call GPU scripts (experiments/gpu_grasp.sh, experiments/gpu_seeds.sh):
#   NAME=gpu_grasp; W=<workdir>; R=$W/results/$NAME; OUT=<returned folder>; source experiments/gpu_stages.sh
# stamp MSG: a timeline line; left: the seconds BUDGET (default 560) still leaves; pack: the
# logs with their progress bars unrolled, the timeline and $OUT/$NAME.tgz (written whole or
# not at all, so a cut call still returns the last complete one).
t0=$(date +%s)
stamp() { echo "[$NAME +$(( $(date +%s) - t0 ))s] $*" | tee -a "$R/timeline.log"; }
left() { echo $(( ${BUDGET:-560} - ($(date +%s) - t0) )); }
# snapshot: $OUT/$NAME.tgz of the results as they are, logs untouched (safe while they grow)
snapshot() { cp "$R/timeline.log" "$OUT/" 2>/dev/null
             tar -C "$W/results" -czf "$OUT/$NAME.tgz.part" "$NAME" 2>/dev/null \
               && mv "$OUT/$NAME.tgz.part" "$OUT/$NAME.tgz"; }
pack() { for f in "$R"/*.log; do [ -f "$f" ] && tr '\r' '\n' < "$f" > "$f.txt" && mv "$f.txt" "$f"; done
         cp "$R/timeline.log" "$OUT/"
         tar -C "$W/results" -czf "$OUT/$NAME.tgz.part" "$NAME" && mv "$OUT/$NAME.tgz.part" "$OUT/$NAME.tgz"; }
