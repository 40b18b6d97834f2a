#!/bin/bash
# Table V ablation at an equal budget: every variant trains 2 epochs (160 steps, batch 2, lr 1e-3, seed 0) on the
# embedded set's 160 train keyframes, 1 thread, then is scored on the val split of the unseen seed-1 set.
# Run from the repository root: bash occmodel/bench/ablation.sh OUTDIR UNSEEN_DATAROOT (made by occviz synth --seed 1)
# (PY=path/to/python to pick the interpreter; a variant whose eval JSON exists is skipped, so a rerun resumes).
# Tables: python -m occmodel.bench.paper_tables ablation NAME=OUTDIR/NAME.eval-REGION.json ...
set -u
OUT=$1; UNSEEN=$2
export OMP_NUM_THREADS=1 PYTHONPATH=$PWD
PY=${PY:-python}
common="--epochs 2 --batch-size 2 --lr 1e-3 --threads 1"
variants=(
  "six-3sw-se-cb|--cameras all --sweeps 3"
  "six-1sw-se-cb|--cameras all --sweeps 1"
  "six-3sw-nose-cb|--cameras all --sweeps 3 --no-se"
  "six-3sw-se-ce|--cameras all --sweeps 3 --loss ce"
  "front-3sw-se-cb|--cameras CAM_FRONT --sweeps 3"
  "six-5sw-se-cb|--cameras all --sweeps 5"
)
for v in "${variants[@]}"; do
  name=${v%%|*}; args=${v#*|}
  [ -f "$OUT/$name.eval-all.json" ] && continue
  echo "=== $name: occmodel train $args $common  ($(date -u +%H:%M:%S))"
  /usr/bin/time -f "train wall %e s, max RSS %M KB" $PY -m occmodel.cli train --out "$OUT/$name.safetensors" $args $common 2>&1 | grep -v "━" | tail -4
  for region in all front; do
    case $name in front-*) ;; *) [ $region = front ] && continue ;; esac
    $PY -m occmodel.cli eval --checkpoint "$OUT/$name.safetensors" --data "$UNSEEN" --split val --region $region \
        --json "$OUT/$name.eval-$region.json" 2>&1 | grep -E "completion IoU|mIoU" | head -3
  done
done
echo "=== done $(date -u +%H:%M:%S)"
