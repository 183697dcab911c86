#!/usr/bin/env bash
# Set aside the committed files no benchmark reads on the GPU machine (figures, model weights), so the working tree
# that travels with every device call is ~2 MiB instead of ~11 and tools/lent-gpu/wheels.sh needs 2 parts (calls) not 3:
#   bash tools/lent-gpu/aside.sh out    # before tools/lent-gpu/wheels.sh: tracked *.png and results/*/checkpoints/*.pt into
#                                  #   .gpu/aside.tar (ignored, never carried), then removed from the tree
#   bash tools/lent-gpu/aside.sh back   # after the session: restored from it, checked against git, the tar removed
# Not for `session.sh run`, which reads results/<config>/checkpoints. `out` refuses files with uncommitted
# changes (what is set aside is exactly what git has) and a second `out` before `back`.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
aside=.gpu/aside.tar
case "${1:-}" in
  out)
    [ ! -e "$aside" ] || { echo "error: $aside exists: run 'bash tools/lent-gpu/aside.sh back' first" >&2; exit 1; }
    mapfile -t files < <(git ls-files -- '*.png' 'results/*/checkpoints/*.pt')
    [ ${#files[@]} -gt 0 ] || { echo "gpu_aside: nothing to set aside"; exit 0; }
    if ! git diff --quiet HEAD -- "${files[@]}"; then
      echo "error: set-aside files differ from the last commit (commit or restore them first):" \
        "$(git diff --name-only HEAD -- "${files[@]}" | head -3 | tr '\n' ' ')" >&2
      exit 1
    fi
    mkdir -p .gpu
    grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
    tar cf "$aside.tmp" -- "${files[@]}" && mv "$aside.tmp" "$aside"
    rm -f -- "${files[@]}"
    echo "gpu_aside: ${#files[@]} files ($(du -h "$aside" | cut -f1)) set aside in $aside"
    ;;
  back)
    [ -e "$aside" ] || { echo "error: $aside does not exist: nothing was set aside" >&2; exit 1; }
    files=() kept=0
    while IFS= read -r f; do
      if [ -e "$f" ]; then kept=$(( kept + 1 )); else files+=("$f"); fi  # written since (e.g. new weights): kept
    done < <(tar tf "$aside")
    tar xf "$aside" --skip-old-files
    if [ ${#files[@]} -gt 0 ] && ! git diff --quiet HEAD -- "${files[@]}"; then
      echo "error: restored files differ from the last commit; $aside kept" >&2; exit 1
    fi
    rm "$aside"
    echo "gpu_aside: ${#files[@]} files restored$( [ "$kept" -eq 0 ] || echo ", $kept written since and kept as they are")"
    ;;
  *)
    echo "error: usage: bash tools/lent-gpu/aside.sh out|back" >&2; exit 2
    ;;
esac
