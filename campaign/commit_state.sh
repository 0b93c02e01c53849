#!/bin/bash
# Commit the campaign's run folders every N minutes (default 30) while a run trains,
# so that a machine that stops abruptly loses at most the steps since the last commit.
# Usage: nohup campaign/commit_state.sh [MINUTES] > campaign/logs/commit.log 2>&1 &
# Only campaign/ is staged and committed; other work in the tree is left alone.
# When the newest commit is already a state commit, it is amended instead of adding
# another one: each checkpoint (MBs of binary) then reaches the history once per
# foreground commit, not once per interval.
cd "$(dirname "$0")/.." || exit 1
minutes=${1:-30}
subject="campaign: training state"
while true; do
  sleep $((minutes * 60))
  for try in 1 2 3 4 5; do
    amend=()
    [[ "$(git log -1 --format=%s)" == "$subject"* ]] && amend=(--amend)
    git add campaign && { git diff --cached --quiet -- campaign ||
      git commit -q "${amend[@]}" -m "$subject $(date -u +%FT%TZ)" -- campaign; } && break
    sleep 10  # another git command held the index lock
  done
  echo "$(date -u +%FT%TZ) committed: $(git log -1 --format=%h) ${amend[*]}"
done
