#!/usr/bin/env bash
# One H100 session of the project, in parts that each fit the device tool's 10-minute call:
#   bash bench/gpu_session.sh bench      # simulator, data, training and sampling benchmarks -> results/bench-*.md
#   bash bench/gpu_session.sh profile    # per-kernel simulator profile; torch.compile training and sampling
#   bash bench/gpu_session.sh compiled   # torch.compile sampling (sizes S, B) and compiled prior training only
#   bash bench/gpu_session.sh sim-prior  # simulator benchmark; the prior's training: kernel profile, compiled blocks
#   bash bench/gpu_session.sh dit        # the DiTs' training with compiled blocks, its profile; sampling profile
#   bash bench/gpu_session.sh gathers    # the prior's training after the atomic-free gathers; DiT-B autotuned sampling
#   bash bench/gpu_session.sh dit-min    # the least of dit5 (about 9 minutes): DiT-B / L training, sampling, simulator
#   bash bench/gpu_session.sh dit5       # dit-min + full-scope compile, SDPA kernels, sampling profile, autotuning
#   bash bench/gpu_session.sh dit-sample # DiT-B sampling: eager, compiled, compiled with summed prior tokens
#   bash bench/gpu_session.sh dit-mfu    # training MFU, compiled whole: both widths at batch 512 / 1024, DDPM, the
#                                         paper width autotuned (~9 min)
#   bash bench/gpu_session.sh sim-mfu    # simulator on both schedules (throughput, figures), 768 x 12 MFU over 30 steps
#   bash bench/gpu_session.sh sim        # the simulator only: CPU vs CUDA, throughput, quality (two seed sets), profile
#   bash bench/gpu_session.sh all        # the whole h100 run in one call (MPD_TIMEOUT seconds, default 560)
#   bash bench/gpu_session.sh short      # profile (simulator only) + a shortened run (--set overrides) + compiled benches
#   bash bench/gpu_session.sh prior      # mpd run --config h100 up to 'train prior' (generate, split, prior)
#   bash bench/gpu_session.sh models     # ... up to 'train ddpm' (the Residual DiT, then the DiT-DDPM baseline)
#   bash bench/gpu_session.sh final      # ... sweep, evaluate, report
# The machine has PyTorch but not warp-lang/zarr/matplotlib: they are unpacked into /tmp/site beforehand
# (bench/gpu_wheels.sh stages them and lists the calls). Everything a part writes that should come back is packed
# under $OUT. prior/models/final share runs/h100 only while the machine stays warm between calls. The tree arrives
# without .git: pass MPD_COMMIT=<commit> so the benchmark files name it.
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 NCCL_NVLS_ENABLE=0
export WARP_CACHE_PATH=/tmp/warp-cache MPLBACKEND=Agg
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
run=(python3 cli.py run --config h100)
# The DiT pieces: paper-size training at batch 512, a 768 x 12 backbone for the MFU question, DiT-B sampling.
paper=(python3 bench/train.py --device cuda --config paper --batch 512 --steps 10 --out results/bench-train-paper.md)
large=(--set residual.backbone.hidden_dim=768 --set residual.backbone.depth=12 --set residual.backbone.num_heads=12)
sample=(python3 bench/sample.py --device cuda --batch 1024 --size B --repeats 2)

# Each piece runs under `timeout` so that a hang still leaves time to pack what came back (the call's limit is 600 s).
case "${1:?usage: gpu_session.sh bench|profile|compiled|sim-prior|dit|gathers|dit-min|dit-sample|dit-mfu|sim-mfu|sim|dit5|prior|models|final|all|short}" in
  bench)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 140 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"
    timeout 120 python3 bench/data.py --device cuda --episodes 1024 --batch 1024 --loader-episodes 512 2>&1 | tee "$OUT/bench-data.log"
    timeout 90 python3 bench/train.py --device cuda --batch 256 --steps 10 2>&1 | tee "$OUT/bench-train.log"
    timeout 60 python3 bench/train.py --device cuda --config paper --models residual,ddpm --batch 64 --steps 10 \
      --out results/bench-train-paper.md 2>&1 | tee -a "$OUT/bench-train.log"
    timeout 110 python3 bench/sample.py --device cuda --batch 1024 --size B --modes none,cuda_graph --repeats 2 2>&1 | tee "$OUT/bench-sample.log"
    ;;
  profile)  # where the simulator's GPU time goes, and what torch.compile / a larger batch buy training and sampling
    # Packed after every piece: a call killed at the device's limit still returns what $OUT holds.
    pack() { tar czf "$OUT/results-profile.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 90 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    timeout 40 python3 bench/sim_profile.py --device cuda --batch 1 1024 --steps 3 2>&1 | tee "$OUT/profile-sim.log"; pack
    timeout 50 python3 bench/sample.py --device cuda --batch 1024 --size S --modes none,compile --repeats 2 2>&1 | tee "$OUT/bench-sample.log"; pack
    timeout 100 python3 bench/train.py --device cuda --compile --models prior --batch 64 256 1024 --steps 10 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 60 python3 bench/train.py --device cuda --config paper --models residual,ddpm --batch 512 --steps 10 \
      --out results/bench-train-paper.md 2>&1 | tee -a "$OUT/bench-train.log"; pack
    [ -n "${MPD_SAMPLE_B:-}" ] && timeout 100 python3 bench/sample.py --device cuda --batch 1024 --size B \
      --modes none,cuda_graph,compile --repeats 2 2>&1 | tee -a "$OUT/bench-sample.log"
    true ;;
  compiled)  # what `profile` measures of torch.compile, alone (packed after every piece)
    pack() { tar czf "$OUT/results-compiled.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    # Compiling the 15-block prior per batch shape takes minutes: 120 s ended the last try inside batch 256's compile.
    timeout 300 python3 bench/train.py --device cuda --compile --models prior --batch 256 1024 --steps 10 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 90 python3 bench/sample.py --device cuda --batch 1024 --size S --modes none,compile --repeats 2 2>&1 | tee "$OUT/bench-sample.log"; pack
    timeout 150 python3 bench/sample.py --device cuda --batch 1024 --size B --modes none,cuda_graph,compile --repeats 2 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    true ;;
  sim-prior)  # packed after every piece
    pack() { tar czf "$OUT/results-sim-prior.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 90 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    timeout 60 python3 bench/train_profile.py --device cuda --model prior --batch 64 2>&1 | tee "$OUT/profile-train.log"; pack
    timeout 240 python3 bench/train.py --device cuda --compile blocks --models prior --batch 64 128 256 --steps 10 \
      2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 90 python3 bench/train_profile.py --device cuda --model prior --batch 128 --compile blocks 2>&1 \
      | tee -a "$OUT/profile-train.log"; pack
    true ;;
  dit)  # packed after every piece
    pack() { tar czf "$OUT/results-dit.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 200 python3 bench/train.py --device cuda --config paper --compile blocks --models residual,ddpm --batch 512 \
      --steps 10 --out results/bench-train-paper.md 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 90 python3 bench/train_profile.py --device cuda --config paper --model residual --batch 512 --compile blocks \
      2>&1 | tee "$OUT/profile-train.log"; pack
    timeout 150 python3 bench/sample.py --device cuda --batch 1024 --size B --modes none,compile --repeats 2 --profile \
      2>&1 | tee "$OUT/bench-sample.log"; pack
    true ;;
  gathers)  # packed after every piece
    pack() { tar czf "$OUT/results-gathers.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 120 python3 bench/train.py --device cuda --compile blocks --models prior --batch 128 256 --steps 10 \
      2>&1 | tee "$OUT/bench-train.log"; pack
    if [ -d old_models ]; then  # the same card's baseline: the previous (scattering) message passing, untracked copy
      rm -rf /tmp/old && cp -r . /tmp/old && cp old_models/*.py /tmp/old/models/ && (cd /tmp/old && timeout 60 \
        python3 bench/train.py --device cuda --compile blocks --models prior --batch 128 --steps 10 --out /tmp/old.md \
        2>&1 | tee "$OUT/bench-train-baseline.log")
    fi
    timeout 60 python3 bench/train_profile.py --device cuda --model prior --batch 128 --compile blocks 2>&1 \
      | tee "$OUT/profile-train.log"; pack
    timeout 180 python3 bench/sample.py --device cuda --batch 1024 --size B --modes compile --repeats 2 \
      --compile-mode max-autotune-no-cudagraphs 2>&1 | tee "$OUT/bench-sample.log"; pack
    true ;;
  dit-min)  # packed after every piece, most telling first
    pack() { tar czf "$OUT/results-dit-min.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 45 python3 bench/sim_devices.py 2>&1 | tee "$OUT/sim-devices.log"; pack
    # 45 s ended the first of these inside the compile (974e9fb, H200): compiling the evaluation takes about a minute
    timeout 200 "${sample[@]}" --modes none,compile 2>&1 | tee "$OUT/bench-sample.log"; pack
    timeout 150 "${sample[@]}" --modes compile --prior-tokens summed 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    timeout 55 "${paper[@]}" --compile blocks --models residual "${large[@]}" 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 90 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    timeout 45 "${paper[@]}" --compile blocks --models residual 2>&1 | tee -a "$OUT/bench-train.log"; pack
    true ;;
  dit-sample)  # DiT-B sampling, eager / compiled whole / compiled with summed prior tokens (compiling takes ~1 min)
    pack() { tar czf "$OUT/results-dit-sample.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 240 "${sample[@]}" --modes none,compile 2>&1 | tee "$OUT/bench-sample.log"; pack
    timeout 200 "${sample[@]}" --modes compile --prior-tokens summed 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    true ;;
  dit-mfu)  # training MFU with the sync-free steps: both widths compiled whole at batch 512 and 1024, DDPM whole, the
    # paper width compiled whole and autotuned last (autotuning the whole loss takes minutes); ~9 minutes
    pack() { tar czf "$OUT/results-dit-mfu.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 100 "${paper[@]}" --compile full --models residual "${large[@]}" 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 100 "${paper[@]/512/1024}" --compile full --models residual "${large[@]}" 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 80 "${paper[@]}" --compile full --models residual 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 80 "${paper[@]/512/1024}" --compile full --models residual 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 80 "${paper[@]}" --compile full --models ddpm 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 230 "${paper[@]}" --compile full --compile-mode max-autotune-no-cudagraphs --models residual 2>&1 \
      | tee -a "$OUT/bench-train.log"; pack
    true ;;
  sim-mfu)  # the simulator (both schedules; throughput over whole scripted episodes; issue #2's figures on CUDA; the
    # per-kernel profile), then the 768 x 12 DiT's MFU compiled whole over 30 steps; ~6 minutes
    pack() { tar czf "$OUT/results-sim-mfu.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 80 python3 bench/sim_devices.py 2>&1 | tee "$OUT/sim-devices.log"; pack
    timeout 120 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    long=(python3 bench/train.py --device cuda --config paper --steps 30 --out results/bench-train-paper.md
          --compile full --models residual "${large[@]}")
    timeout 60 python3 bench/sim_quality.py --device cuda 2>&1 | tee "$OUT/sim-quality.log"; pack
    timeout 40 python3 bench/sim_profile.py --device cuda --batch 1 1024 --steps 3 2>&1 | tee "$OUT/profile-sim.log"; pack
    timeout 110 "${long[@]}" --batch 1024 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 90 "${long[@]}" --batch 512 2>&1 | tee -a "$OUT/bench-train.log"; pack
    true ;;
  sim)  # the simulator only: CPU vs CUDA, throughput, issue #2's figures on CUDA (both seed sets), kernel profile
    pack() { tar czf "$OUT/results-sim.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 80 python3 bench/sim_devices.py 2>&1 | tee "$OUT/sim-devices.log"; pack
    timeout 120 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    timeout 60 python3 bench/sim_quality.py --device cuda 2>&1 | tee "$OUT/sim-quality.log"; pack
    timeout 60 python3 bench/sim_quality.py --device cuda --seeds 106 107 108 109 110 111 112 \
      --out results/sim-quality-heldout.md 2>&1 | tee -a "$OUT/sim-quality.log"; pack
    timeout 40 python3 bench/sim_profile.py --device cuda --batch 1 1024 --steps 3 2>&1 | tee "$OUT/profile-sim.log"; pack
    true ;;
  dit5)  # packed after every piece; the autotuned pieces last, as the whole may outrun one call's 10 minutes
    pack() { tar czf "$OUT/results-dit5.tgz" results; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
    timeout 70 "${paper[@]}" --compile blocks --models residual,ddpm 2>&1 | tee "$OUT/bench-train.log"; pack
    timeout 70 "${paper[@]}" --compile full --models residual 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 50 "${paper[@]}" --compile blocks --models residual --sdpa flash 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 50 "${paper[@]}" --compile blocks --models residual --sdpa efficient 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 70 "${paper[@]}" --compile blocks --models residual "${large[@]}" 2>&1 | tee -a "$OUT/bench-train.log"; pack
    timeout 60 "${sample[@]}" --modes none,compile --profile 2>&1 | tee "$OUT/bench-sample.log"; pack
    timeout 50 "${sample[@]}" --modes compile --prior-tokens summed 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    timeout 45 "${sample[@]}" --modes compile --sdpa flash 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    timeout 90 python3 bench/sim.py --device cuda --batch 1 1024 4096 --repeats 2 2>&1 | tee "$OUT/bench-sim.log"; pack
    timeout 60 python3 bench/sim_devices.py 2>&1 | tee "$OUT/sim-devices.log"; pack
    timeout 150 "${sample[@]}" --modes compile --compile-mode max-autotune-no-cudagraphs 2>&1 | tee -a "$OUT/bench-sample.log"; pack
    timeout 150 "${paper[@]}" --compile blocks --compile-mode max-autotune-no-cudagraphs --models residual 2>&1 \
      | tee -a "$OUT/bench-train.log"; pack
    true ;;
  prior) timeout 560 "${run[@]}" --until "train prior" 2>&1 | tee "$OUT/run-prior.log" ;;
  models) timeout 560 "${run[@]}" --until "train ddpm" 2>&1 | tee "$OUT/run-models.log" ;;
  final) timeout 560 "${run[@]}" 2>&1 | tee "$OUT/run-final.log" ;;
  all)
    [ -n "${MPD_PROFILE:-}" ] && timeout 40 python3 bench/sim_profile.py --device cuda --batch 1 1024 --steps 3 2>&1 | tee "$OUT/profile-sim.log"
    timeout "${MPD_TIMEOUT:-560}" "${run[@]}" "${@:2}" 2>&1 | tee "$OUT/run-all.log" ;;
  short)  # one call for a short lease: simulator profile, a shortened h100 run, then compiled training/sampling
    timeout 40 python3 bench/sim_profile.py --device cuda --batch 1 1024 --steps 3 2>&1 | tee "$OUT/profile-sim.log"
    timeout "${MPD_TIMEOUT:-420}" "${run[@]}" "${@:2}" 2>&1 | tee "$OUT/run-all.log"
    run_status=${PIPESTATUS[0]}
    timeout 60 python3 bench/train.py --device cuda --compile --models prior --batch 256 --steps 10 2>&1 | tee "$OUT/bench-train.log"
    timeout 45 python3 bench/sample.py --device cuda --batch 1024 --size S --modes none,compile --repeats 2 2>&1 | tee "$OUT/bench-sample.log"
    (exit "$run_status") ;;
  *) echo "unknown part $1" >&2; exit 2 ;;
esac
status=${PIPESTATUS[0]}
# Results, metrics logs and the report with its figures, in one file (the tool returns at most 8).
tar czf "$OUT/results-$1.tgz" results $(ls -d runs/h100/results runs/h100/checkpoints/*/metrics.jsonl \
  runs/h100/data/raw/manifest.json runs/h100/data/splits/split.json 2>/dev/null) 2>/dev/null
exit "$status"
