# Sourced by run.sh and run_round2.sh: measure MODEL OUT_DIR flies MODEL's 48 measurement
# rollouts (24 training starts x 2, heading seed 9000, turn-memory search rule) into OUT_DIR,
# unless OUT_DIR/results.csv exists. Needs $PILOT and stamp().
measure() {
  local model=$1 out=$2 sha
  [ -f "$out/results.csv" ] && return 0
  stamp "measure $model start"
  sha=$(sha256sum "$model" | cut -d' ' -f1)
  $PILOT eval --models "$(realpath "$model")" --sha256 "$sha" --task stationary --start-set train \
    --starts 24 --rollouts 2 --heading-seed 9000 --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$out")" \
    --search-rule turn-memory > "$out.log" 2>&1
  stamp "measure $model done"
}
