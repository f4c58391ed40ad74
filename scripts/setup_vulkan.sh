#!/usr/bin/env bash
# Install Mesa's software Vulkan driver (lavapipe) where the machine has no NVIDIA Vulkan driver.
#
# SAPIEN 3.0.3 needs Mesa >= 24.3 (docs/NOTES: older lavapipe lacks a device extension it asks for).
#   - Debian 12 (bookworm): the bookworm-backports build, served from the same URI as the
#     machine's existing Debian apt source (no mirror host is written here).
#   - Debian 13 (trixie) and newer: the stock package.
# Idempotent: does nothing when a suitable driver is already installed.
set -euo pipefail

MIN_MESA="24.3"
NVIDIA_ICDS=(/usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json)

for icd in "${NVIDIA_ICDS[@]}"; do
  if [ -f "$icd" ]; then
    echo "setup_vulkan: NVIDIA Vulkan driver found ($icd); leaving Vulkan alone."
    exit 0
  fi
done

installed_mesa() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }
mesa_ok() {
  local v; v=$(installed_mesa)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge "$MIN_MESA"
}

if mesa_ok && ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  echo "setup_vulkan: mesa-vulkan-drivers $(installed_mesa) already installed."
  exit 0
fi

fail() {
  echo "setup_vulkan: cannot install the software Vulkan driver: $*. Install mesa-vulkan-drivers >= $MIN_MESA (Debian 12: from bookworm-backports) and libvulkan1, then rerun 'make setup'." >&2
  exit 1
}

command -v apt-get >/dev/null 2>&1 || fail "apt-get not found (not a Debian system)"
if [ "$(id -u)" -eq 0 ]; then
  SUDO=()
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  SUDO=(sudo -n)
else
  fail "not root and no password-less sudo"
fi

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
apt_args=()
if [ "$codename" = "bookworm" ]; then
  # Reuse the URI of the machine's existing Debian source for bookworm (deb822 or one-line format).
  uri=$(awk 'BEGIN { RS = ""; FS = "\n" }
             {
               u = ""; ok = 0
               for (i = 1; i <= NF; i++) {
                 if ($i ~ /^URIs:/) { split($i, f, /[ \t]+/); u = f[2] }
                 if ($i ~ /^Suites:/ && $i ~ /[ \t]bookworm([ \t]|$)/) ok = 1
               }
               if (ok && u != "") { print u; exit }
             }' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
  if [ -z "$uri" ]; then
    uri=$(grep -hs -E '^deb[[:space:]]' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
            | awk '$3 == "bookworm" {print $2; exit}' || true)
  fi
  [ -n "$uri" ] || fail "no Debian apt source found to derive the bookworm-backports URI from"
  list=/etc/apt/sources.list.d/physmani-bookworm-backports.list
  line="deb $uri bookworm-backports main"
  if ! grep -qsF "$line" "$list"; then
    echo "$line" | "${SUDO[@]}" tee "$list" >/dev/null
  fi
  apt_args=(-t bookworm-backports)
elif [ -z "$codename" ]; then
  fail "unknown Debian release (no VERSION_CODENAME in /etc/os-release)"
fi

echo "setup_vulkan: installing mesa-vulkan-drivers ${apt_args[*]:-} ..."
"${SUDO[@]}" apt-get update -qq || fail "apt-get update failed"
DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -qq "${apt_args[@]}" \
  mesa-vulkan-drivers libvulkan1 >/dev/null || fail "apt-get install failed"
mesa_ok || fail "installed mesa-vulkan-drivers $(installed_mesa) is older than $MIN_MESA"
echo "setup_vulkan: mesa-vulkan-drivers $(installed_mesa) installed."
