#!/usr/bin/env bash
# Run one command inside a tiny QEMU guest (software emulation, TCG) whose kernel has
# SocketCAN and a virtual CAN interface vcan0 up: for machines whose own kernel has no AF_CAN.
#
#   scripts/vcan_guest.sh [--setup-only] [--timeout SECONDS] -- CMD [ARG...]
#
# The guest boots a stock Debian kernel with a busybox initramfs, mounts this machine's root
# filesystem read-only over virtio-9p (so the host's Python and the repo's .venv run inside
# unchanged, at the same paths), puts tmpfs on /tmp, /run, /var/tmp and /dev/shm, brings up
# lo and vcan0, runs CMD in the current directory and powers off.  The guest has no network
# device.  CMD's output is shown; the exit status is CMD's.
#
# First use sets the guest up (idempotent; later runs reuse it, offline) in the ignored cache
# folder .cache/vcan-guest/ (or $VCAN_GUEST_CACHE): installs the Debian packages
# qemu-system-x86 and busybox-static with apt-get when they are missing (as root), fetches the
# kernel image package that linux-image-amd64 depends on with `apt-get download`, unpacks the
# kernel and the few modules needed (can, can-raw, can-dev, vcan, virtio, 9p), and builds the
# initramfs.  No /dev/kvm is needed.
#
# Exit status: CMD's; 3 when the guest cannot be set up here (one line starting
# "vcan_guest: cannot set up the guest:" says why); 4 when the guest ran but did not report
# CMD's exit status (timeout, crash: see its output).
#
# Environment: VCAN_GUEST_TIMEOUT (seconds for one boot-run-poweroff, default 900),
# VCAN_GUEST_NO_INSTALL=1 (never apt-get install), VCAN_GUEST_CACHE (cache folder),
# VCAN_GUEST_QEMU (the QEMU binary, default qemu-system-x86_64).
# The guest is for functional tests only, never for timing: its CPU is emulated (~27x slower).
set -uo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${VCAN_GUEST_CACHE:-$root/.cache/vcan-guest}"
timeout_s="${VCAN_GUEST_TIMEOUT:-900}"
setup_only=0

usage() { echo "usage: $0 [--setup-only] [--timeout SECONDS] -- CMD [ARG...]" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --setup-only) setup_only=1; shift ;;
        --timeout) [ $# -ge 2 ] || usage; timeout_s="$2"; shift 2 ;;
        --) shift; break ;;
        -h|--help) sed -n '2,27p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) break ;;
    esac
done
[ "$setup_only" = 1 ] || [ $# -gt 0 ] || usage

say() { echo "vcan_guest: $*" >&2; }
cannot() { echo "vcan_guest: cannot set up the guest: $*" >&2; exit 3; }

# ------------------------------------------------------------------ setup (idempotent)

# Modules the guest needs; their dependencies are found from the .ko files themselves.
WANT_MODULES="virtio_pci 9pnet_virtio 9p can can-raw vcan"
QEMU="${VCAN_GUEST_QEMU:-qemu-system-x86_64}"
BUSYBOX=/bin/busybox

pkg_installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'install ok installed'; }

apt_ok() { command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" -eq 0 ]; }

apt_update_once() {
    [ -n "${_apt_updated:-}" ] && return 0
    _apt_updated=1
    say "apt-get update"
    timeout 600 apt-get update -q >"$cache/apt-update.log" 2>&1 \
        || { tail -5 "$cache/apt-update.log" >&2; return 1; }
}

ensure_host_packages() {
    local need=()
    command -v "$QEMU" >/dev/null 2>&1 || need+=(qemu-system-x86)
    pkg_installed busybox-static && [ -x "$BUSYBOX" ] || need+=(busybox-static)
    [ ${#need[@]} -eq 0 ] && return 0
    if [ "${VCAN_GUEST_NO_INSTALL:-0}" = 1 ] || ! apt_ok; then
        cannot "missing ${need[*]} (Debian packages) and no apt-get as root to install them"
    fi
    say "installing ${need[*]} with apt-get"
    local i
    for i in 1 2; do
        if DEBIAN_FRONTEND=noninteractive timeout 900 apt-get install -y -q --no-install-recommends \
                "${need[@]}" >"$cache/apt-install.log" 2>&1; then
            return 0
        fi
        [ "$i" = 1 ] && { apt_update_once || break; }
    done
    tail -5 "$cache/apt-install.log" >&2
    cannot "apt-get install ${need[*]} failed (no network to the package archive?)"
}

kernel_package() {  # the package that linux-image-amd64 depends on, e.g. linux-image-6.1.0-58-amd64
    apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}'
}

fetch_kernel() {
    local k="$cache/kernel"
    [ -f "$k/ok" ] && return 0
    command -v apt-get >/dev/null 2>&1 && command -v dpkg-deb >/dev/null 2>&1 \
        || cannot "no apt-get/dpkg-deb to fetch a Debian kernel image"
    local pkg
    pkg="$(kernel_package)"
    if [ -z "$pkg" ]; then
        apt_ok && apt_update_once
        pkg="$(kernel_package)"
    fi
    [ -n "$pkg" ] || cannot "apt-cache does not know linux-image-amd64 (run apt-get update; no package archive?)"
    rm -rf "$cache/dl" "$k"
    mkdir -p "$cache/dl" "$k"
    say "downloading $pkg"
    (cd "$cache/dl" && timeout 900 apt-get download -q -o APT::Sandbox::User=root "$pkg") \
        >"$cache/apt-download.log" 2>&1 \
        || { tail -5 "$cache/apt-download.log" >&2; cannot "apt-get download $pkg failed (no network to the package archive?)"; }
    local deb
    deb="$(ls "$cache"/dl/*.deb 2>/dev/null | head -1)"
    [ -n "$deb" ] || cannot "apt-get download $pkg left no .deb"
    say "unpacking the kernel and the modules needed from $(basename "$deb")"
    # Only the kernel and the module folders needed (the whole package is ~400 MB unpacked).
    local l='./lib/modules/*/kernel'
    dpkg-deb --fsys-tarfile "$deb" 2>/dev/null | tar -x -C "$k" --wildcards './boot/vmlinuz-*' \
        "$l/net/can/*" "$l/drivers/net/can/*" "$l/net/9p/*" "$l/fs/9p/*" "$l/fs/netfs/*" \
        "$l/fs/fscache/*" "$l/drivers/virtio/*" \
        || cannot "unpacking $deb failed"
    ls "$k"/boot/vmlinuz-* >/dev/null 2>&1 || cannot "no kernel image in $deb"
    rm -rf "$cache/dl"
    touch "$k/ok"
}

mod_file() {  # path of module $1 (- and _ are the same in module names) under the unpacked tree
    local a="${1//_/-}" b="${1//-/_}"
    find "$cache/kernel/lib/modules" \( -name "$a.ko" -o -name "$a.ko.xz" -o -name "$a.ko.zst" \
        -o -name "$b.ko" -o -name "$b.ko.xz" -o -name "$b.ko.zst" \) 2>/dev/null | head -1
}

mod_depends() {  # the depends= field of a module's .modinfo
    local f="$1"
    case "$f" in
        *.xz) xz -dc "$f" ;;
        *.zst) zstd -dc "$f" ;;
        *) cat "$f" ;;
    esac | tr '\0' '\n' | sed -n 's/^depends=//p' | head -1 | tr ',' ' '
}

ORDER=()
add_module() {  # depth first: dependencies before the module
    local m="$1" d f
    for d in "${ORDER[@]:-}"; do [ "$d" = "$m" ] && return 0; done
    for d in "${VISITING[@]:-}"; do [ "$d" = "$m" ] && cannot "module dependency loop at $m"; done
    VISITING+=("$m")
    f="$(mod_file "$m")"
    [ -n "$f" ] || cannot "module $m not found in the kernel package (built in? then drop it from WANT_MODULES)"
    for d in $(mod_depends "$f"); do add_module "$d"; done
    ORDER+=("$m")
}

build_initramfs() {
    local out="$cache/initrd.cpio" stamp="$cache/initrd.ok"
    [ -f "$stamp" ] && [ -f "$out" ] && [ "$(cat "$stamp")" = "$(initrd_key)" ] && return 0
    VISITING=()
    ORDER=()
    local m
    for m in $WANT_MODULES; do add_module "$m"; done
    local t="$cache/initrd.tmp"
    rm -rf "$t"
    mkdir -p "$t"/{bin,dev,proc,sys,mnt,lib/modules}
    cp "$BUSYBOX" "$t/bin/busybox"
    : >"$t/modules.order"
    for m in "${ORDER[@]}"; do
        local f
        f="$(mod_file "$m")"
        case "$f" in
            *.xz) xz -dc "$f" >"$t/lib/modules/$m.ko" ;;
            *.zst) zstd -dc "$f" >"$t/lib/modules/$m.ko" ;;
            *) cp "$f" "$t/lib/modules/$m.ko" ;;
        esac || cannot "copying module $m failed"
        echo "$m" >>"$t/modules.order"
    done
    guest_init >"$t/init"
    chmod 755 "$t/init"
    (cd "$t" && find . | "$BUSYBOX" cpio -o -H newc >"$out.new" 2>/dev/null) || cannot "building the initramfs failed"
    mv "$out.new" "$out"
    rm -rf "$t"
    initrd_key >"$stamp"
    say "initramfs built: modules ${ORDER[*]}"
}

initrd_key() {  # changes when this script (its init) or the busybox binary changes
    cat "${BASH_SOURCE[0]}" "$BUSYBOX" | sha256sum | cut -c1-16
}

guest_init() {
    cat <<'INIT'
#!/bin/busybox sh
# Init of the vcan guest (written by scripts/vcan_guest.sh).
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in $(cat /modules.order); do
    insmod "/lib/modules/$m.ko" || echo "vcan_guest(init): insmod $m failed"
done
cmd= repo= nonce=
for w in $(cat /proc/cmdline); do
    case "$w" in
        vcan_cmd=*) cmd="${w#vcan_cmd=}" ;;
        vcan_repo=*) repo="${w#vcan_repo=}" ;;
        vcan_nonce=*) nonce="${w#vcan_nonce=}" ;;
    esac
done
finish() {
    echo "VCAN_GUEST_EXIT_${nonce}=$1"
    poweroff -f
    sleep 10
}
o=trans=virtio,version=9p2000.L,msize=524288,cache=loose,ro
mount -t 9p -o "$o" hostroot /mnt || { echo "vcan_guest(init): mounting the host root failed"; finish 124; }
mount -t proc proc /mnt/proc
mount -t sysfs sys /mnt/sys
mount -t devtmpfs dev /mnt/dev
mkdir -p /mnt/dev/shm /mnt/dev/pts
mount -t tmpfs -o mode=1777 shm /mnt/dev/shm
mount -t devpts devpts /mnt/dev/pts
for d in /tmp /run /var/tmp; do
    [ -d "/mnt$d" ] && mount -t tmpfs -o mode=1777 tmpfs "/mnt$d"
done
if [ -n "$repo" ]; then   # the repo again, at its own path (it may be under /tmp)
    mkdir -p "/mnt$repo" && mount -t 9p -o "$o" repo "/mnt$repo" \
        || { echo "vcan_guest(init): mounting the repo at $repo failed"; finish 124; }
fi
chroot /mnt /sbin/ip link set up lo
chroot /mnt /sbin/ip link add dev vcan0 type vcan && chroot /mnt /sbin/ip link set up vcan0 \
    || { echo "vcan_guest(init): creating vcan0 failed"; finish 124; }
chroot /mnt /usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin HOME=/tmp \
    LANG=C.UTF-8 TERM=dumb PYTHONDONTWRITEBYTECODE=1 VCAN_GUEST=1 /bin/sh "$cmd" </dev/null
finish $?
INIT
}

setup() {
    mkdir -p "$cache" || cannot "cannot create $cache"
    exec 9>"$cache/.lock"
    flock -w 1800 9 || cannot "another setup holds $cache/.lock"
    [ "$(uname -m)" = x86_64 ] || cannot "this script boots an x86_64 guest; this machine is $(uname -m)"
    ensure_host_packages
    fetch_kernel
    build_initramfs
    exec 9>&-
}

t0=$(date +%s.%N)
setup
t1=$(date +%s.%N)
say "$(awk -v a="$t0" -v b="$t1" 'BEGIN{printf "setup %.1f s", b-a}') (cache: ${cache#"$root"/})"
[ "$setup_only" = 1 ] && exit 0

# ------------------------------------------------------------------ one run

case "$root$PWD" in *[[:space:]]*) cannot "the repo or working directory path has white space (kernel command line)";; esac
kernel="$(ls "$cache"/kernel/boot/vmlinuz-* | head -1)"
mkdir -p "$cache/run"
nonce="$$$RANDOM"
cmdfile="$cache/run/cmd-$nonce.sh"
log="$cache/run/console-$nonce.log"
{
    printf 'cd %q || exit 125\nexec' "$PWD"
    printf ' %q' "$@"
    printf '\n'
} >"$cmdfile"
qpid=
cleanup() {
    [ -n "$qpid" ] && kill "$qpid" 2>/dev/null
    rm -f "$cmdfile" "$log"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# The serial console goes to a log file, shown as it grows; stdin is /dev/null.  timeout
# --foreground keeps QEMU in this script's process group (a group kill reaches it too).
: >"$log"
timeout --foreground -k 10 "$timeout_s" "$QEMU" -nographic -no-reboot -monitor none -serial stdio \
    -accel tcg,thread=multi -cpu max -M q35 -m 2048 -smp 2 -nic none \
    -kernel "$kernel" -initrd "$cache/initrd.cpio" \
    -append "console=ttyS0 quiet loglevel=3 panic=-1 vcan_cmd=$cmdfile vcan_repo=$root vcan_nonce=$nonce" \
    -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
    -virtfs "local,path=$root,mount_tag=repo,security_model=none,readonly=on,multidevs=remap" \
    </dev/null >"$log" 2>&1 &
qpid=$!
tail -n +1 -s 0.2 -f --pid="$qpid" "$log" | sed -u 's/\r//g' &
tpid=$!
wait "$qpid"        # (a signal to this script interrupts the wait: the trap stops QEMU)
qrc=$?
qpid=
wait "$tpid" 2>/dev/null    # tail ends by itself once QEMU has (after showing the rest)
t2=$(date +%s.%N)
rc="$(sed -n "s/^.*VCAN_GUEST_EXIT_${nonce}=\([0-9]*\).*$/\1/p" "$log" | tail -1)"
run_s="$(awk -v a="$t1" -v b="$t2" 'BEGIN{printf "%.1f", b-a}')"
if [ -z "$rc" ]; then
    if [ "$qrc" = 124 ] || [ "$qrc" = 137 ]; then
        say "the guest did not finish within ${timeout_s} s (killed after ${run_s} s)"
    else
        say "the guest ended without reporting the command's exit status (qemu exit $qrc, ${run_s} s)"
    fi
    exit 4
fi
say "guest run ${run_s} s, command exit status $rc"
exit "$rc"
