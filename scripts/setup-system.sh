#!/usr/bin/env bash
# System packages the project needs, from Debian's archive (idempotent; fast when all is present).
#   libusb-1.0-0, libgomp1  : shared libraries open3d loads
#   postgresql-<major>-postgis-3 : PostGIS for the running PostgreSQL server (only with --postgres)
#   chromium, chromium-driver    : headless browser for the HTML viewer's tests (only with --browser)
#   npm (and nodejs)             : installs buf, the wire contract's linter (only with --node)
set -euo pipefail

want_postgres=0
want_browser=0
want_node=0
for arg in "$@"; do
  case "$arg" in
    --postgres) want_postgres=1 ;;
    --browser) want_browser=1 ;;
    --node) want_node=1 ;;
    *) echo "setup-system: unknown option $arg (use --postgres, --browser, --node)" >&2; exit 2 ;;
  esac
done

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

missing=()
for pkg in libusb-1.0-0 libgomp1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done

if [ "$want_browser" = 1 ]; then
  for pkg in chromium chromium-driver; do dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg"); done
fi

if [ "$want_node" = 1 ] && ! command -v npm >/dev/null 2>&1; then
  missing+=(npm)
fi

pg_ready() { pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; }

if [ "$want_postgres" = 1 ]; then
  if ! pg_ready; then
    echo "setup-system: starting the local PostgreSQL server"
    for version in $(ls /etc/postgresql 2>/dev/null); do
      as_root pg_ctlcluster --skip-systemctl-redirect "$version" main start || true
    done
    for _ in $(seq 1 30); do pg_ready && break; sleep 1; done
    pg_ready || { echo "setup-system: PostgreSQL is not running on 127.0.0.1:5432" >&2; exit 1; }
  fi
  major=$(psql -At -h 127.0.0.1 -U postgres -d postgres -c "SHOW server_version_num" | awk '{print int($1 / 10000)}')
  has_postgis=$(psql -At -h 127.0.0.1 -U postgres -d postgres -c "SELECT count(*) FROM pg_available_extensions WHERE name = 'postgis'")
  [ "$has_postgis" = "1" ] || missing+=("postgresql-${major}-postgis-3")
fi

if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup-system: installing ${missing[*]}"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
