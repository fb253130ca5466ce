#!/usr/bin/env bash
# Install lumocap on a lab host: a venv in /opt/lumocap, config in /etc/lumocap,
# systemd units, the udev rule for the USB trigger.  Run as root from a checkout.
set -euo pipefail
src=$(cd "$(dirname "$0")/.." && pwd)
id -u lumocap >/dev/null 2>&1 || useradd --system --groups video,plugdev --home /var/lib/lumocap lumocap
install -d -o lumocap -g lumocap /var/lib/lumocap/sessions
install -d /etc/lumocap
[ -f /etc/lumocap/studio.toml ] || install -m 644 "$src/deploy/studio.example.toml" /etc/lumocap/studio.toml
python3 -m venv /opt/lumocap/venv
/opt/lumocap/venv/bin/pip install --upgrade pip
/opt/lumocap/venv/bin/pip install "$src"
for unit in "$src"/deploy/*.service; do install -m 644 "$unit" /etc/systemd/system/; done
if [ -f "$src/deploy/99-lumocap-trigger.rules" ]; then
  install -m 644 "$src/deploy/99-lumocap-trigger.rules" /etc/udev/rules.d/
  udevadm control --reload-rules || true
fi
systemctl daemon-reload
echo "installed; edit /etc/lumocap/studio.toml, then e.g.:"
echo "  systemctl enable --now capture-node@cam1 reconstruct-node lumocap-record"
