#!/usr/bin/env bash
# Side-by-side: `portplan ingest` against SimpleITK's ImageSeriesReader + .nii.gz writing, on the shared series.
# Installs SimpleITK from PyPI if it is missing. Prints a Markdown table (median of 3 runs, peak RSS of the last).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -c "import SimpleITK" 2>/dev/null || python3 -m pip install -q SimpleITK
cargo build --release -q
BIN=target/release/portplan
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
median() { sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }
echo "| data set | voxels | volume MB | portplan s | portplan peak MB | SimpleITK s | SimpleITK peak MB |"
echo "|---|---|---|---|---|---|---|"
for name in chest-midrc-419639-000082 wholebody-tcga-de-a4ma abdomen-totalseg-example; do
  dir=../shared/data/ct/$name
  [ -d "$dir" ] || { echo "| $name | skipped: not found | | | | | |"; continue; }
  pt=(); st=()
  for run in 1 2 3; do
    /usr/bin/time -f "%e %M" -o "$TMP/t" "$BIN" -q ingest "$dir" --out "$TMP/out" --force
    read -r s kb < "$TMP/t"; pt+=("$s"); pkb=$kb
    /usr/bin/time -f "%e %M" -o "$TMP/t" python3 bench/sitk_ingest.py "$dir" "$TMP/sitk.nii.gz" > /dev/null
    read -r s kb < "$TMP/t"; st+=("$s"); skb=$kb
  done
  vox=$(python3 -c "import json;g=json.load(open('$TMP/out/ingest/manifest.json'))['metadata']['geometry']['dims'];print(g[0]*g[1]*g[2])")
  mb=$(python3 -c "print(f'{$vox*2/1e6:.0f}')")
  echo "| $name | $vox | $mb | $(printf '%s\n' "${pt[@]}" | median) | $((pkb/1024)) | $(printf '%s\n' "${st[@]}" | median) | $((skb/1024)) |"
done
