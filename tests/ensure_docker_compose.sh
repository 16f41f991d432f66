#!/usr/bin/env bash
# tests/deploy validates docker-compose.yml with Debian's docker-compose (1.29); there
# is no Docker engine here, `config -q` needs none. Install it when missing and we may
# (root + apt), the way ensure_chromium.sh installs chromium.
set -u
if command -v docker-compose >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "ensure_docker_compose: installing Debian's docker-compose to validate docker-compose.yml"
  export DEBIAN_FRONTEND=noninteractive
  (apt-get install -y -qq --no-install-recommends docker-compose \
    || (apt-get update -qq && apt-get install -y -qq --no-install-recommends docker-compose)) \
    >/tmp/ensure_docker_compose.log 2>&1 \
    || { echo "ensure_docker_compose: install failed, see /tmp/ensure_docker_compose.log"; tail -5 /tmp/ensure_docker_compose.log; }
else
  echo "ensure_docker_compose: docker-compose missing and cannot install it here; the compose validation test will skip (and fail under CI=true)"
fi
exit 0
