#!/usr/bin/env bash
# The browser tests drive Debian's chromium (Playwright's own browser download cannot
# work offline). Install it from Debian's packages when missing and we may (root + apt).
set -u
if [ -x /usr/bin/chromium ]; then exit 0; fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "ensure_chromium: installing Debian's chromium for the browser tests"
  export DEBIAN_FRONTEND=noninteractive
  (apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core) >/tmp/ensure_chromium.log 2>&1 \
    || { echo "ensure_chromium: install failed, see /tmp/ensure_chromium.log"; tail -5 /tmp/ensure_chromium.log; }
else
  echo "ensure_chromium: /usr/bin/chromium missing and cannot install it here; browser tests will skip"
fi
exit 0
