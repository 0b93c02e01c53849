#!/bin/bash
# Commit the campaign's run folders every N minutes (default 20) while a run trains,
# so that a session that ends abruptly loses at most the steps since the last commit.
# Usage: nohup campaign/commit_state.sh [MINUTES] > campaign/logs/commit.log 2>&1 &
# Only campaign/ is staged and committed; other work in the tree is left alone.
cd "$(dirname "$0")/.." || exit 1
minutes=${1:-20}
while true; do
  sleep $((minutes * 60))
  for try in 1 2 3 4 5; do
    git add campaign && { git diff --cached --quiet -- campaign ||
      git commit -q -m "campaign: training state $(date -u +%FT%TZ)" -- campaign; } && break
    sleep 10  # another git command held the index lock
  done
  echo "$(date -u +%FT%TZ) committed: $(git log -1 --format=%h)"
done
