#!/bin/sh
# PID 1 of the User-Mode Linux guest that tests/vcan/harness.py boots.
#
# The harness copies this script into a fresh run directory on the host and boots
# UML with init=<run dir>/init; the guest sees the host's root through hostfs, so
# the run directory, the repository and its .venv are all visible here.
#
# Read from the run directory:
#   modules      kernel modules to load, one path a line, in order
#   env.sh       the environment of the inner command (exports)
#   command.sh   changes to the working directory and sets "$@" to the command
# Written to it:
#   status       the inner command's exit status, or 126 when the guest could not
#                be set up.  UML itself exits 0 whatever happens in here, so this
#                file is the only verdict.

PATH=/usr/sbin:/usr/bin:/sbin:/bin
export PATH
run_dir=${0%/*}

power_off() {
    sync
    # sysrq needs no init system (Debian's halt is systemctl, absent in slim
    # images); it acts asynchronously, hence the sleep.  If all else fails,
    # leaving this script panics the kernel, which ends UML as well.
    echo o > /proc/sysrq-trigger
    sleep 10
    halt -f
    exit 1
}

setup_failed() {
    echo "uml init: $*"
    dmesg 2>/dev/null | tail -n 20
    echo 126 > "$run_dir/status"
    power_off
}

mount -t proc proc /proc || setup_failed "cannot mount /proc"
mount -t sysfs sysfs /sys || setup_failed "cannot mount /sys"
# /dev is the guest's own devtmpfs; Zenoh's shared memory needs a tmpfs /dev/shm.
mkdir -p /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /dev/shm \
    || setup_failed "cannot mount a tmpfs on /dev/shm"
# HOME and TMPDIR of the inner run live on a guest tmpfs: private to this run
# (the host's /tmp is shared) and without a host round trip per syscall.
mount -t tmpfs -o mode=0755 tmpfs "$run_dir/scratch" \
    || setup_failed "cannot mount a tmpfs on $run_dir/scratch"
ip link set lo up || setup_failed "cannot bring lo up"

while read -r module; do
    insmod "$module" || setup_failed "cannot load $module"
done < "$run_dir/modules"
{ ip link add dev vcan0 type vcan && ip link set up vcan0; } \
    || setup_failed "cannot create vcan0"

# Processes in here run 10-200 times slower than on the host while vcan delivers
# a burst at once: the default socket receive buffer overflows in a burst of a
# few thousand frames, which would be an artefact of the guest, not a finding.
echo 16777216 > /proc/sys/net/core/rmem_max
echo 4194304 > /proc/sys/net/core/rmem_default

. "$run_dir/env.sh"
mkdir -p "$HOME" "$TMPDIR" || setup_failed "cannot create HOME and TMPDIR"
. "$run_dir/command.sh"
"$@"
echo $? > "$run_dir/status"
power_off
