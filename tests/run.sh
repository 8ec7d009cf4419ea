#!/usr/bin/env bash
# The project's one test command (README, .ci/run): installs what the tests need, then runs them.
set -uo pipefail
cd "$(dirname "$0")/.."

python -m pip install --quiet --disable-pip-version-check -e ".[all,test]" || { echo "pip install failed"; exit 1; }

# Debian packages for the browser, network-namespace and compose tests: installed when root;
# without them those tests skip and say why.
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  need=()
  command -v ip >/dev/null || need+=(iproute2)
  command -v chromium >/dev/null || need+=(chromium chromium-driver)
  command -v docker-compose >/dev/null || need+=(docker-compose)
  # Mesa's EGL and its software rasteriser (llvmpipe): the GL engine of the depth renderer
  for pkg in libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
  done
  if [ ${#need[@]} -gt 0 ]; then
    echo "installing Debian packages: ${need[*]}"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}") \
      >/tmp/freezeframe-apt.log 2>&1 || echo "apt-get install failed (see /tmp/freezeframe-apt.log): the tests that need ${need[*]} will skip"
  fi
else
  echo "not root: Debian packages (iproute2, chromium, docker-compose, Mesa EGL) not installed; tests needing them skip"
fi

# The person-segmentation model (from the mediapipe wheel on PyPI, converted to ONNX).
freezeframe models install || echo "freezeframe models install failed: the tests that need the model will skip"

python -m pytest "$@"
rc=$?
if [ $rc -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi
exit $rc
