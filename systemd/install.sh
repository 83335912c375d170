#!/bin/sh
# Install roughlog as a systemd service on the vehicle computer (run as root).
#
#   systemd/install.sh [SOURCE_DIR]
#
# - creates the system user and group "roughlog" (sysusers.d), member of "dialout"
#   for the serial ADC / GPS;
# - installs roughlog into its own virtual environment /opt/roughlog (the unit's
#   ExecStart is /opt/roughlog/bin/roughlog);
# - installs the unit as /etc/systemd/system/roughlog.service and, if there is none
#   yet, an example configuration /etc/roughlog/roughlog.toml (all defaults, to edit);
# - checks the configuration with `roughlog check --config-only`, then enables and
#   starts the service.
# Re-running it upgrades roughlog in place and keeps the configuration.
set -eu

src=${1:-$(cd "$(dirname "$0")/.." && pwd)}
prefix=/opt/roughlog
unit_dir=/etc/systemd/system
conf_dir=/etc/roughlog

[ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root" >&2; exit 1; }
[ -f "$src/pyproject.toml" ] || { echo "install.sh: $src is not the roughlog source tree" >&2; exit 1; }

# The user: sysusers.d makes it reproducible (systemd-sysusers), useradd otherwise.
mkdir -p /etc/sysusers.d
cat > /etc/sysusers.d/roughlog.conf <<'SYSUSERS'
u roughlog - "roughlog rail roughness logger" /var/lib/roughlog
m roughlog dialout
SYSUSERS
if command -v systemd-sysusers >/dev/null 2>&1; then
    systemd-sysusers /etc/sysusers.d/roughlog.conf
elif ! id roughlog >/dev/null 2>&1; then
    useradd --system --home-dir /var/lib/roughlog --no-create-home --shell /usr/sbin/nologin \
        --groups dialout roughlog
fi

python3 -m venv "$prefix"
"$prefix/bin/pip" install --upgrade "$src"

install -m 0644 "$src/systemd/roughlog.service" "$unit_dir/roughlog.service"
install -d -m 0750 -o root -g roughlog "$conf_dir"
if [ ! -f "$conf_dir/roughlog.toml" ]; then
    install -m 0640 -o root -g roughlog "$src/docs/roughlog.example.toml" "$conf_dir/roughlog.toml"
    echo "install.sh: wrote $conf_dir/roughlog.toml (defaults): edit sources, channels and vehicle id"
fi

"$prefix/bin/roughlog" check --config "$conf_dir/roughlog.toml" --config-only
if command -v systemd-analyze >/dev/null 2>&1; then
    systemd-analyze verify "$unit_dir/roughlog.service"
fi
if [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    systemctl enable --now roughlog.service
    systemctl --no-pager status roughlog.service || true
else
    echo "install.sh: systemd is not running here; enable later with: systemctl enable --now roughlog"
fi
