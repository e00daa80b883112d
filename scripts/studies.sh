#!/usr/bin/env bash
# Every policy study that docs/results quotes for issue 19, from seeds, in turn. Each step resumes from what it
# finished (demonstrations, checkpoints, rollouts), so after an interruption run the same command again.
#
#   scripts/studies.sh                     # all steps, in the order below
#   scripts/studies.sh fragile-fd compare  # some steps (each needs the steps it names as "after")
#   scripts/studies.sh --print [STEP...]   # the commands only, nothing run
#
# Steps (cost on the 2-core VM, two processes at a time; docs/results/README.md has the measured ones):
#   fragile            ACT and Haptic-ACT, 2 training seeds each, 50 held-out seeds each (~4 h)
#   fragile-ablations  after fragile: chunk execution, and Haptic-ACT told 0 N (~10 + ~12 min)
#   fragile-fd         Haptic-ACT trained with force dropout 0.5 (~2 h)
#   fragile-dart       Haptic-ACT on noise-injected (DART) demonstrations, then ACT on them too (~2 h + ~2 h)
#   fragile-dagger     after fragile-dart: a round of simulated DAgger on its Haptic-ACT checkpoints (~1 h)
#   fragile-dagger2    after fragile-dart: the same, the expert also correcting the closure and the arm (~1 h)
#   fragile-margin     how far a closure error may go before the scripted grasp breaks the block (~10 min;
#                      it reruns in full)
#   fragile-wide       ACT and Haptic-ACT on demonstrations with a wider reach (pre-shape 0.25, not 0.5): a
#                      screening (seed 0), its hands on the scripted arm, then seed 1 (~1.6 h + 25 min + ~1.6 h)
#   pick               the paper's pick-and-place, 2 training seeds per model (~4 h)
#   heavy              the heavy block (~4 h)
#   compare            after the fragile steps: the success rates across studies (seconds)
#
# Environment: WORK (runs/studies: every study's folder), PYTHON (.venv/bin/python), AMP (auto: bf16 where the
# hardware has it; the committed results ran bf16 on a CPU with AVX512-BF16), WORKERS (2: processes per stage),
# NICE (0; run in a session of its own, `setsid scripts/studies.sh`, it sets its autogroup's too: see below).
# The reports land in WORK/<study>/report; docs/results/policy-cpu-small-fragile holds the committed ones (compare
# them with the regenerated: the same seeds give the same episodes, to the rounding of another CPU).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-runs/studies}
PYTHON=${PYTHON:-.venv/bin/python}
W=${WORKERS:-2}
COMMON=(--collect-workers "$W" --train-workers "$W" --eval-workers "$W" --amp "${AMP:-auto}")
STEPS=(fragile fragile-ablations fragile-fd fragile-dart fragile-dagger fragile-dagger2 fragile-margin fragile-wide
       pick heavy compare)
STEPS_ALL=("${STEPS[@]}")
PRINT=
if [[ "${1:-}" == "--print" ]]; then PRINT=1; shift; fi
(( $# )) && STEPS=("$@")
for step in "${STEPS[@]}"; do  # all names checked before anything runs
    case " ${STEPS_ALL[*]} " in
    *" $step "*) ;;
    *) echo "scripts/studies.sh: unknown step '$step'; the steps: ${STEPS_ALL[*]}" >&2
       exit 2 ;;
    esac
done

# With autogroup scheduling (Linux's default, /proc/sys/kernel/sched_autogroup_enabled) CPU time is shared between
# sessions first, so `nice` alone does not yield to another session: measured here, two trainings at nice 19 in a
# session of their own (setsid) took 60 % of a core each beside the test suite and two burners at nice 0. A script
# that leads its own session gives its whole autogroup the nice level as well.
read -r -a stat < /proc/$$/stat  # field 6: the session id (the command name, field 2, is "(bash)": no spaces)
if [[ -z "$PRINT" && "${NICE:-0}" != 0 && -w /proc/self/autogroup && "${stat[5]}" == "$$" ]]; then
    echo "$NICE" 2> /dev/null > /proc/self/autogroup || echo "scripts/studies.sh: could not set the autogroup's nice" >&2
fi

policy() {  # one command: printed, then run (unless --print)
    echo "+ policy $*"
    [[ -n "$PRINT" ]] || nice -n "${NICE:-0}" "$PYTHON" -m policy.cli "$@"
}

ckpts() {  # study folder, model: its training seeds' last checkpoints
    echo "$1/ckpt/$2-s0/last.pt" "$1/ckpt/$2-s1/last.pt"
}

dagger_round() {  # folder, group name, the expert's extra take-over rules: DAgger on the DART Haptic-ACT checkpoints
    local out=$1 name=$2 s
    shift 2
    for s in 0 1; do
        policy correct "$WORK/study-fragile-dart/ckpt/haptic-act-s$s/last.pt" --out "$out/corrections-s$s" -n 50 \
            --seed 2000 "$@"
    done
    for s in 0 1; do
        policy train "$WORK/study-fragile-dart/demos/part-0" "$WORK/study-fragile-dart/demos/part-1" \
            "$out/corrections-s$s" --corrections --init "$WORK/study-fragile-dart/ckpt/haptic-act-s$s/last.pt" \
            --preset cpu-small --model haptic-act --task fragile --seed "$s" --epochs 150 --checkpoint-every 25 \
            --amp off --resume --no-progress --out "$out/ckpt/haptic-act-s$s"
    done
    # shellcheck disable=SC2046
    policy eval $(ckpts "$out" haptic-act) --names "$name,$name" -n 50 --seed 1000 --task fragile --threads 1 \
        --no-scripted --temporal-ensemble 0.01 --resume --out "$out/report"
}

F=$WORK/study-fragile
G=$WORK/dagger-fragile
for step in "${STEPS[@]}"; do
    case "$step" in
    fragile)
        policy study --task fragile --out "$F" "${COMMON[@]}" ;;
    fragile-ablations)
        # shellcheck disable=SC2046  # the checkpoint lists are meant to split
        policy eval $(ckpts "$F" act) $(ckpts "$F" haptic-act) --names act,act,haptic-act,haptic-act -n 50 \
            --seed 1000 --task fragile --threads 1 --no-scripted --query-every 10 --out "$WORK/fragile-chunk-execution"
        # shellcheck disable=SC2046
        policy eval $(ckpts "$F" haptic-act) --names haptic-act-zero,haptic-act-zero -n 50 --seed 1000 \
            --task fragile --threads 1 --no-scripted --temporal-ensemble 0.01 --force-input zero \
            --out "$WORK/fragile-zero-force" ;;
    fragile-fd)
        policy study --task fragile --out "$WORK/study-fragile-fd" --force-dropout 0.5 --models haptic-act \
            "${COMMON[@]}" ;;
    fragile-dart)  # the screening first (its report is copied before the second run rewrites it)
        policy study --task fragile --out "$WORK/study-fragile-dart" --closure-noise 0.02 --models haptic-act \
            "${COMMON[@]}"
        [[ -n "$PRINT" ]] || cp -r "$WORK/study-fragile-dart/report" "$WORK/study-fragile-dart/report-haptic-act"
        policy study --task fragile --out "$WORK/study-fragile-dart" --closure-noise 0.02 "${COMMON[@]}" ;;
    fragile-dagger)  # the expert's corrections on seeds 2000-2049, a fine-tuning on them, the study's seeds
        dagger_round "$G" haptic-act-dagger ;;
    fragile-dagger2)  # the same, the expert also taking over a hand closing ahead or an arm off its way in
        dagger_round "$WORK/dagger2-fragile" haptic-act-dagger2 --lead-limit 0.1 --stray-limit 0.02 ;;
    fragile-margin)
        policy margin --preshape 0.5,0.25 --lead 0.05,0.1,0.125,0.15,0.2,0.3 --over 0.05,0.1,0.15,0.2 -n 50 --seed 1000 \
            --out "$WORK/fragile-margin" ;;
    fragile-wide)  # the screening (training seed 0; its report kept), its hands on the scripted arm, then both seeds
        W=$WORK/study-fragile-wide
        policy study --task fragile --out "$W" --preshape 0.25 --train-seeds 0 "${COMMON[@]}"
        [[ -n "$PRINT" || -e "$W/report-seed0" ]] || cp -r "$W/report" "$W/report-seed0"
        ARM=(--arm scripted --preshape 0.25 --task fragile --threads 1 --no-scripted --resume)
        policy eval "$W/ckpt/act-s0/last.pt" "$W/ckpt/haptic-act-s0/last.pt" --names act-arm,haptic-act-arm \
            "${ARM[@]}" --temporal-ensemble 0.01 -n 50 --seed 1000 --out "$WORK/fragile-wide-scripted-arm"
        for m in act haptic-act; do
            policy eval "$W/ckpt/$m-s0/last.pt" --names "$m-arm-chunk" "${ARM[@]}" --query-every 10 -n 20 \
                --seed 1000 --out "$WORK/fragile-wide-scripted-arm-chunk/$m"
        done
        policy study --task fragile --out "$W" --preshape 0.25 "${COMMON[@]}" ;;
    pick)
        policy study --task pick_place --out "$WORK/study-pick" "${COMMON[@]}" ;;
    heavy)
        policy study --task heavy --out "$WORK/study-heavy" "${COMMON[@]}" ;;
    compare)
        policy compare "$F/report/report.json:act" "$F/report/report.json:haptic-act" \
            "$WORK/study-fragile-fd/report/report.json:haptic-act" \
            "$WORK/study-fragile-dart/report/report.json:act" "$WORK/study-fragile-dart/report/report.json:haptic-act" \
            "$G/report/report.json:haptic-act-dagger" \
            "$WORK/study-fragile-wide/report/report.json:act" "$WORK/study-fragile-wide/report/report.json:haptic-act" \
            --names act,haptic-act,haptic-act-fd,act-dart,haptic-act-dart,haptic-act-dagger,act-wide,haptic-act-wide \
            --out "$WORK/compare-fragile" ;;
    esac
done
