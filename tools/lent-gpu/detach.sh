#!/usr/bin/env bash
# A job longer than one device call (10 minutes): the lent machine ends whatever a call leaves running, except a
# process that began its own session, which runs on while the machine is held (warm ~30 s between calls, given back
# after 30 minutes held). So one call starts the job detached and the calls after it, each within ~30 s of the last,
# wait on it and bring back what it has written so far (docs/gpu.md, "A job past one call").
#
#   bash tools/lent-gpu/detach.sh start DIR COMMAND...    COMMAND in a session of its own, its output in DIR/log, its exit
#                                                    status in DIR/rc once it ends; returns at once. Refused while
#                                                    a job started in DIR still runs.
#   bash tools/lent-gpu/detach.sh wait DIR SECONDS [DEST] until the job ends or SECONDS pass, then copies DIR's files into
#                                                    DEST ($OUT) either way; exits with the job's status once it has
#                                                    ended, 75 while it still runs.
# The job inherits the call's environment (PYTHONPATH, MPD_COMMIT, ...); bound it with `timeout` inside COMMAND so
# it ends, and writes what it measured (`python -m bench.peers` does on SIGTERM), before the machine goes back.
set -uo pipefail
still_running=75

running() {  # running DIR: a job started there has not ended
  [ -f "$1/pid" ] && [ ! -f "$1/rc" ] && kill -0 "$(cat "$1/pid")" 2>/dev/null
}

case "${1:-}" in
  start)
    [ $# -ge 3 ] || { echo "usage: detach.sh start DIR COMMAND..." >&2; exit 2; }
    dir=$2; shift 2
    mkdir -p "$dir" || exit 1
    if running "$dir"; then
      echo "gpu_detach: a job started in $dir still runs (pid $(cat "$dir/pid")): wait on it" >&2; exit 1
    fi
    rm -f "$dir/rc" "$dir/log" "$dir/pid"
    # The job's own shell records its pid and, once COMMAND ends, its status (written whole: rc appears complete).
    setsid bash -c 'echo $$ > "$0/pid"; "$@" > "$0/log" 2>&1; echo $? > "$0/rc.tmp" && mv "$0/rc.tmp" "$0/rc"' \
      "$dir" "$@" < /dev/null > /dev/null 2>&1 &
    for _ in $(seq 50); do [ -f "$dir/pid" ] && break; sleep 0.1; done
    [ -f "$dir/pid" ] || { echo "gpu_detach: the job in $dir did not start" >&2; exit 1; }
    echo "gpu_detach: started pid $(cat "$dir/pid") in $dir: $*"
    ;;
  wait)
    [ $# -ge 3 ] || { echo "usage: detach.sh wait DIR SECONDS [DEST]" >&2; exit 2; }
    dir=$2 seconds=$3 dest=${4:-}
    [[ $seconds =~ ^[0-9]+$ ]] || { echo "gpu_detach: SECONDS must be a whole number, not '$seconds'" >&2; exit 2; }
    [ -f "$dir/pid" ] || { echo "gpu_detach: no job was started in $dir" >&2; exit 1; }
    end=$(( SECONDS + seconds ))
    while running "$dir" && [ "$SECONDS" -lt "$end" ]; do sleep 1; done
    if [ -n "$dest" ]; then
      mkdir -p "$dest" && find "$dir" -maxdepth 1 -type f ! -name '*.tmp' -exec cp {} "$dest"/ \;
    fi
    if [ -f "$dir/rc" ]; then
      rc=$(cat "$dir/rc")
      echo "gpu_detach: the job in $dir ended with status $rc"
      exit "$rc"
    fi
    if running "$dir"; then
      echo "gpu_detach: the job in $dir still runs after $seconds s; its log ends:"
      tail -n 3 "$dir/log" 2>/dev/null
      exit "$still_running"
    fi
    echo "gpu_detach: the job in $dir ended without a status (killed?)" >&2
    exit 1
    ;;
  *)
    echo "usage: detach.sh start DIR COMMAND... | wait DIR SECONDS [DEST]" >&2; exit 2
    ;;
esac
