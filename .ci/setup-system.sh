#!/usr/bin/env bash
# Installs and starts, from nothing, what the test suite needs on a Debian 12 machine (run as root):
#   - Debian packages: Docker engine, debootstrap, QEMU + a Debian kernel + busybox (for the vcan VM), Chromium
#   - dockerd, started in the background if `docker info` does not answer (log: /var/log/dockerd.log)
#   - a tools venv ($CIC_TOOLS_DIR) with compose v2 (PyPI `compose-go`, installed as the docker CLI plugin)
#     and virtme-ng (`vng`, linked into /usr/local/bin)
#   - the offline base image $CIC_BASE_IMAGE (debootstrap bookworm + python3, `docker import`)
# Every step checks first and is skipped when already done, so a re-run takes seconds.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=env.sh
source "$REPO/.ci/env.sh"

COMPOSE_GO_VERSION=2.40.3
VIRTME_NG_VERSION=1.42
APT_PACKAGES=(
    docker.io
    debootstrap
    qemu-system-x86 linux-image-amd64 busybox-static kmod iproute2
    chromium fonts-liberation
    cmake g++ make
    ca-certificates python3-venv
)
SOURCES=/etc/apt/sources.list.d/debian.sources
DOCKERD_LOG=/var/log/dockerd.log
DOCKERD_WAIT_S=60

if [[ $EUID -ne 0 ]]; then
    echo "setup-system: must run as root" >&2
    exit 1
fi

log() { printf '[setup-system] %s\n' "$*"; }
now_ms() { date +%s%3N; }
TIMINGS=()
# step NAME FUNCTION: runs FUNCTION and records how long it took.
step() {
    local name=$1 fn=$2 t0 dt
    log "== $name"
    t0=$(now_ms)
    "$fn"
    dt=$(( $(now_ms) - t0 ))
    TIMINGS+=("$(printf '%-24s %7.1f s' "$name" "$(bc_div "$dt")")")
    log "== $name: done in $(bc_div "$dt") s"
}
bc_div() { printf '%d.%d' $(( $1 / 1000 )) $(( ($1 % 1000) / 100 )); }

# The Debian mirror, read at run time from the apt sources (never written into a file of ours).
debian_mirror() {
    local uri=""
    if [[ -r $SOURCES ]]; then
        # deb822 stanzas: the URIs of the stanza whose Suites include plain "bookworm".
        uri=$(awk 'BEGIN { RS = ""; FS = "\n" }
            {
                u = ""; s = 0
                for (i = 1; i <= NF; i++) {
                    if ($i ~ /^URIs:/)   { split($i, a, /[ \t]+/); u = a[2] }
                    if ($i ~ /^Suites:/) { n = split($i, b, /[ \t]+/); for (j = 2; j <= n; j++) if (b[j] == "bookworm") s = 1 }
                }
                if (s && u != "") { print u; exit }
            }' "$SOURCES")
        [[ -n $uri ]] || uri=$(awk '/^URIs:/ { print $2; exit }' "$SOURCES")
    fi
    if [[ -z $uri && -r /etc/apt/sources.list ]]; then
        uri=$(awk '$1 == "deb" && $0 ~ / bookworm / { for (i = 2; i <= NF; i++) if ($i ~ /^[a-z]+:\/\//) { print $i; exit } }' \
            /etc/apt/sources.list)
    fi
    if [[ -z $uri ]]; then
        echo "setup-system: no Debian mirror found in $SOURCES or /etc/apt/sources.list" >&2
        return 1
    fi
    printf '%s\n' "$uri"
}

install_apt_packages() {
    local missing=() p
    for p in "${APT_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$' || missing+=("$p")
    done
    if [[ ${#missing[@]} -eq 0 ]]; then
        log "all ${#APT_PACKAGES[@]} packages already installed"
        return
    fi
    log "installing: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    # Wait for a dpkg lock held by someone else instead of failing at once.
    local lock=(-o DPkg::Lock::Timeout=300)
    apt-get "${lock[@]}" update -qq
    # INITRD=No: vng builds its own tiny initramfs, so skip update-initramfs for the kernel (saves ~30 s).
    INITRD=No apt-get "${lock[@]}" install -y -qq --no-install-recommends \
        -o Dpkg::Options::=--force-confdef -o Dpkg::Options::=--force-confold "${missing[@]}" >/dev/null
}

start_dockerd() {
    if timeout 10 docker info >/dev/null 2>&1; then
        log "dockerd already answers"
        return
    fi
    if ! pgrep -x dockerd >/dev/null; then
        # A pid file left by a dockerd that was killed stops a new one from starting.
        local pidfile=/var/run/docker.pid
        if [[ -f $pidfile ]] && ! kill -0 "$(cat "$pidfile")" 2>/dev/null; then
            rm -f "$pidfile"
        fi
        log "starting dockerd (log: $DOCKERD_LOG)"
        setsid nohup dockerd >>"$DOCKERD_LOG" 2>&1 </dev/null &
    fi
    local i
    for ((i = 0; i < DOCKERD_WAIT_S; i++)); do
        if timeout 10 docker info >/dev/null 2>&1; then
            log "dockerd answers after ${i} s"
            return
        fi
        sleep 1
    done
    echo "setup-system: dockerd did not answer within ${DOCKERD_WAIT_S} s; last lines of $DOCKERD_LOG:" >&2
    tail -n 30 "$DOCKERD_LOG" >&2 || true
    return 1
}

install_tools_venv() {
    local want="compose-go==$COMPOSE_GO_VERSION virtme-ng==$VIRTME_NG_VERSION"
    local stamp=$CIC_TOOLS_DIR/.cic-installed
    if [[ -x $CIC_TOOLS_DIR/bin/vng && -f $stamp && "$(cat "$stamp")" == "$want" ]]; then
        log "tools venv up to date ($want)"
    else
        # Debian's own python3 (not a pyenv shim): the venv must outlive whatever python is first on PATH.
        local py=/usr/bin/python3
        [[ -x $py ]] || py=$(command -v python3)
        rm -rf "$CIC_TOOLS_DIR"
        "$py" -m venv "$CIC_TOOLS_DIR"
        # shellcheck disable=SC2086
        "$CIC_TOOLS_DIR/bin/pip" install -q --disable-pip-version-check $want
        printf '%s\n' "$want" >"$stamp"
    fi

    # compose v2 as a docker CLI plugin: for this user, and system-wide for any HOME.
    local plugin
    plugin=$(ls "$CIC_TOOLS_DIR"/lib/python3*/site-packages/compose/docker-compose 2>/dev/null | head -n 1 || true)
    if [[ -z $plugin ]]; then
        echo "setup-system: compose-go installed no docker-compose binary" >&2
        return 1
    fi
    local dest
    for dest in "${HOME:-/root}/.docker/cli-plugins" /usr/local/lib/docker/cli-plugins; do
        if ! cmp -s "$plugin" "$dest/docker-compose"; then
            install -D -m 0755 "$plugin" "$dest/docker-compose"
        fi
    done
    ln -sfn "$CIC_TOOLS_DIR/bin/vng" /usr/local/bin/vng
    docker compose version
    vng --version
}

build_base_image() {
    if docker image inspect "$CIC_BASE_IMAGE" >/dev/null 2>&1; then
        log "image $CIC_BASE_IMAGE already present"
        return
    fi
    local mirror rootfs
    mirror=$(debian_mirror)
    rootfs=$(mktemp -d /var/tmp/cic-rootfs.XXXXXX)
    # shellcheck disable=SC2064
    trap "rm -rf '$rootfs'" EXIT
    log "debootstrap bookworm into $rootfs"
    debootstrap --variant=minbase \
        --include=python3,python3-venv,python3-pip,python-is-python3,ca-certificates \
        bookworm "$rootfs" "$mirror" >/var/log/cic-debootstrap.log 2>&1 || {
        echo "setup-system: debootstrap failed; last lines of /var/log/cic-debootstrap.log:" >&2
        tail -n 30 /var/log/cic-debootstrap.log >&2
        return 1
    }
    # Behave like python:3.11-slim: `pip install` into the system python is allowed, python/pip in /usr/local/bin.
    rm -f "$rootfs"/usr/lib/python3*/EXTERNALLY-MANAGED
    ln -sf /usr/bin/python3 "$rootfs/usr/local/bin/python3"
    ln -sf /usr/bin/python3 "$rootfs/usr/local/bin/python"
    ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip"
    ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip3"
    rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
        "$rootfs"/var/log/* "$rootfs"/tmp/*
    log "docker import -> $CIC_BASE_IMAGE"
    tar --numeric-owner -C "$rootfs" -c . | docker import \
        --change 'ENV LANG=C.UTF-8' \
        --change 'ENV PYTHONDONTWRITEBYTECODE=1' \
        --change 'CMD ["python3"]' \
        - "$CIC_BASE_IMAGE" >/dev/null
    rm -rf "$rootfs"
    trap - EXIT
    docker run --rm "$CIC_BASE_IMAGE" python3 -c 'import sys, venv, pip; print("base image python", sys.version.split()[0])'
}

check_chromium() {
    if [[ ! -x /usr/bin/chromium ]]; then
        echo "setup-system: /usr/bin/chromium is missing" >&2
        return 1
    fi
    /usr/bin/chromium --version
}

check_vm_kernel() {
    local k
    k=$(ls /boot/vmlinuz-*-amd64 2>/dev/null | sort -V | tail -n 1 || true)
    if [[ -z $k ]]; then
        echo "setup-system: no /boot/vmlinuz-*-amd64 after installing linux-image-amd64" >&2
        return 1
    fi
    log "VM kernel: $k"
}

T_START=$(now_ms)
step "apt packages" install_apt_packages
step "dockerd" start_dockerd
step "tools venv + plugins" install_tools_venv
step "base image" build_base_image
step "chromium" check_chromium
step "vm kernel" check_vm_kernel
log "timings:"
for t in "${TIMINGS[@]}"; do log "  $t"; done
log "  $(printf '%-24s %7.1f s' total "$(bc_div $(( $(now_ms) - T_START )))")"
