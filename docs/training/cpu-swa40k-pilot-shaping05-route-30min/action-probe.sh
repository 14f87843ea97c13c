#!/bin/bash
# For each seed's final average, its greedy actions on 160 frames (seconds 40-199 of one crowd,
# seed 7) of a robot held fixed at a cell, at 2:1 and at 5:1: does the policy act differently at
# the two ratios from the same cell? Run from the project's root after scripts/seeds.sh has
# trained the study (it reads runs/seeds/); prints one line per cell and ratio.
S=runs/seeds/cpu-swa40k-pilot-shaping05-route-30min
for pos in 0,4.0 0,5.0 0,6.0 0.2,7.0 1.2,4.2; do
  for ratio in 2:1 5:1; do
    d=/tmp/fr/$ratio-$pos; rm -rf $d
    target/release/deploy frames --out $d --ratio $ratio --seed 7 --count 200 --resolution 84 --robot $pos -q
    line="$pos $ratio:"
    for s in 0 1 2; do
      ck=$(ls $S/seed-$s/checkpoints/*/average.safetensors | tail -1)
      counts=$(target/release/deploy run --weights $ck --source png-dir --period-ms 0 --frames $d 2>&1 | awk -F'[ =]' '/action=/{t=$2; if (t>=40) print $6}' | sort | uniq -c | awk '{printf "%s %s, ", $2, $1}')
      line="$line  seed $s: $counts"
    done
    echo "$line"
  done
done
