#!/usr/bin/env bash
# One command to check the benchmark's training on a GPU machine (and, slowly, on a CPU):
# a synthetic store, every network on every task it suits, a fixed number of steps, and
# steps/s, samples/s and the loader's share of each step. Exits non-zero on any failure.
#
#   bash bench/gpu_check.sh            # GPU: the full networks, bf16-mixed, batches of 64, 2 loader workers
#   bash bench/gpu_check.sh --cpu      # CPU: the -small networks, tiny windows and store (what the tests run)
#
# Environment: PYTHON (default .venv/bin/python), DATA (a folder kept between runs;
# default a temporary one, removed), NETWORKS (comma-separated), STEPS, WORKERS, SESSIONS,
# SESSION_SECONDS override the defaults.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-$here/.venv/bin/python}"
mode=gpu
for a in "$@"; do
    case "$a" in
        --cpu) mode=cpu ;;
        --gpu) mode=gpu ;;
        -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument $a (--cpu or --gpu)" >&2; exit 2 ;;
    esac
done

if [[ -z "${DATA:-}" ]]; then
    data="$(mktemp -d -t e2t-gpu-check.XXXXXX)"
    trap 'rm -rf "$data"' EXIT
else
    data="$DATA"
    mkdir -p "$data"
fi

if [[ "$mode" == gpu ]]; then
    if ! "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
        echo "gpu_check.sh: no CUDA device is visible to PyTorch (run with --cpu to check on the CPU)" >&2
        exit 1
    fi
    nets="tds,neuropose,sensingdynamics,vemg2pose"
    args=(--accelerator gpu --precision bf16-mixed --batch-size 64 --window 4000
          --workers "${WORKERS:-2}" --lightning-steps "${STEPS:-30}" --threads 4)
    sessions="${SESSIONS:-12}"; seconds="${SESSION_SECONDS:-60}"
else
    nets="tds-small,neuropose-small,sensingdynamics-small,vemg2pose-small"
    args=(--accelerator cpu --precision 32-true --batch-size 2 --window 600
          --workers "${WORKERS:-0}" --lightning-steps "${STEPS:-4}" --threads 2)
    sessions="${SESSIONS:-5}"; seconds="${SESSION_SECONDS:-3}"
fi
if "$py" -c 'import importlib.util, sys; sys.exit(0 if importlib.util.find_spec("e2t.models.cldm") else 1)'; then
    nets="$nets,$([[ "$mode" == gpu ]] && echo cldm || echo cldm-small)"
fi
nets="${NETWORKS:-$nets}"

echo "gpu_check.sh: $mode, networks $nets, store of $sessions sessions of $seconds s in $data"
exec "$py" "$here/bench/bench_train.py" --data "$data" --sessions "$sessions" --seconds "$seconds" \
    --networks "$nets" --tasks emg2pose,emg2tendon,tendon2pose --check "${args[@]}"
