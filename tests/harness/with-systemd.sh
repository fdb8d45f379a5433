#!/bin/bash
# with-systemd.sh RUN_DIR -- boot a User-Mode-Linux guest whose PID 1 is the host's own systemd,
# run RUN_DIR/inside.sh in it as root once the system is up, power off.
# ewbd test harness (tests/harness/systemd.py drives it; tests/harness/README.md "systemd").
# Adapted from the measured recipe shared/systemd-uml/with-systemd.sh.
#
# The caller prepares RUN_DIR (world-readable; the guest mounts it read-write through hostfs):
#   root/       copied over the guest's / before systemd starts (units, /etc/ewbd, ...)
#   binds       optional, lines "HOST_DIR GUEST_DIR": bind mounts made before systemd starts
#   inside.sh   run by bash as root after `systemctl is-system-running --wait`, in RUN_DIR
# and finds afterwards in RUN_DIR/out: boot.txt (is-system-running, systemd-analyze, failed
# units), inside.txt (the script's output), inside.rc, journal.txt (the whole boot), and
# times.txt (the phases in seconds). Exit status: inside.sh's; 125 = the guest itself failed.
#
# The guest: the host's / read-only through hostfs as the lower layer of an overlay whose upper
# layer is a tmpfs (nothing is written to the host but RUN_DIR); CAN modules loaded; the vcan
# interfaces $SD_IFACES (default "can0": the rig's CAN interface, here a vcan) created before
# systemd, so udev reports them and sys-subsystem-net-devices-can0.device is plugged; the units
# the host itself enables under /etc/systemd/system/*.wants masked (they are the host's, not the
# test's), and /tmp kept (Debian's tmpfiles would empty it).
# Knobs: SD_IFACES, SD_TIMEOUT (180 s), SD_MEM (1G), SD_UML_CACHE, SD_NICE (-10), SD_CONSOLE=1 (guest console
# into RUN_DIR/console.log at loglevel 6).
set -uo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${SD_UML_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-systemd-uml}
RUN=$(cd "${1:?usage: with-systemd.sh RUN_DIR}" && pwd) || exit 125
[ -s "$RUN/inside.sh" ] || { echo "with-systemd: $RUN/inside.sh missing" >&2; exit 125; }
SD_UML_CACHE=$CACHE bash "$HERE/setup-systemd-uml.sh" || exit 125
I=$(cat "$CACHE/interp")
# re-point the short ld.so symlink atomically (another run may be exec'ing it)
[ "$I" = "$CACHE/ld.so" ] || [ "$(readlink "$I" 2>/dev/null)" = "$CACHE/ld.so" ] \
  || { ln -sfn "$CACHE/ld.so" "$I.$$" && mv -Tf "$I.$$" "$I"; } || exit 125
EXTRA=; [ -d "$CACHE/udev-root" ] && [ ! -e /lib/systemd/systemd-udevd ] && EXTRA=$CACHE/udev-root
chmod 755 "$RUN"; rm -rf "$RUN/out"; mkdir -p "$RUN/out" "$RUN/root" "$RUN/ov"; touch "$RUN/binds"

cat > "$RUN/sd-preinit.sh" <<'SDEOF'
#!/bin/bash
# PID 1 of the guest before systemd: modules, the overlay root, guest-only config, vcan
# interfaces; then exec systemd as PID 1.
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
RUN=$sdrun
T_INIT=$(date +%s.%N)
off() { echo "sd-preinit: $*" > /dev/console; echo "$*" > "$RUN/preinit-error" 2>/dev/null; echo o > /proc/sysrq-trigger; sleep 30; }
mount -t proc proc /proc || off "mount proc"
mount -t sysfs sysfs /sys
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev
# finit_module(2) through perl (perl-base is Essential): no kmod needed. binfmt_misc too: systemd-binfmt
# mounts it for the host's /usr/lib/binfmt.d, and without kmod on the host nothing could load it on
# demand (the boot was "degraded": proc-sys-fs-binfmt_misc.mount failed)
perl -e 'for $m (@ARGV) { open(my $f, "<", "$ENV{sdmods}/kernel/$m.ko") or die "$m: $!\n";
           my $p = ""; syscall(313, fileno($f), $p, 0) == 0 or $!{EEXIST} or die "finit_module $m: $!\n"; }' \
  fs/overlayfs/overlay fs/autofs/autofs4 fs/binfmt_misc drivers/net/can/dev/can-dev drivers/net/can/vcan net/can/can net/can/can-raw net/can/can-bcm \
  || off "module load failed"
OV=$RUN/ov; mount -t tmpfs -o mode=755 tmpfs "$OV" || off "tmpfs"   # (made by with-systemd.sh: / is read-only here)
NR=$OV/root; mkdir -p "$OV/upper" "$OV/work" "$NR"
mount -t overlay overlay -o "lowerdir=/,upperdir=$OV/upper,workdir=$OV/work" "$NR" || off "overlay mount"
mount -t hostfs -o "$RUN" hostfs "$NR$RUN" || off "hostfs run dir"   # read-write: results go to the host
echo "$T_INIT" > "$NR$RUN/t_init"
: > "$NR/etc/fstab"; echo ewbd-sd > "$NR/etc/hostname"
printf 'd /tmp 1777 root root -\nq /var/tmp 1777 root root -\n' > "$NR/etc/tmpfiles.d/tmp.conf"
mkdir -p "$NR/usr/lib/modules"; ln -sfn "$sdmods" "$NR/usr/lib/modules/$(uname -r)"
E=$NR/etc/systemd/system
for w in "$E"/*.wants/*; do [ -L "$w" ] && ln -sfn /dev/null "$E/${w##*/}"; done   # the host's own enabled units
for u in ${sdmask//,/ }; do ln -sfn /dev/null "$E/$u"; done
[ -n "${sdextra:-}" ] && cp -a "$sdextra/." "$NR/"     # e.g. the unpacked udev package
cp -a "$RUN/root/." "$NR/"                              # the caller's files
while read -r src dst; do
  [ -n "$src" ] || continue; mkdir -p "$NR$dst" && mount --bind "$src" "$NR$dst" || off "bind $src $dst"
done < "$RUN/binds"
mkdir -p "$E/multi-user.target.wants"; ln -sfn "$E/sd-driver.service" "$E/multi-user.target.wants/"
ip link set lo up
for i in ${sdifs//,/ }; do ip link add dev "$i" type vcan && ip link set "$i" up || off "cannot create $i"; done
date +%s.%N > "$NR$RUN/t_systemd"
exec switch_root "$NR" /lib/systemd/systemd
SDEOF

cat > "$RUN/sd-driver.sh" <<'SDEOF'
#!/bin/bash
# In the guest (sd-driver.service, after multi-user.target), as root.
RUN=$1; O=$RUN/out
date +%s.%N > "$RUN/t_driver"
{ echo "is-system-running: $(systemctl is-system-running --wait)"; systemd-analyze 2>&1; systemctl --failed --no-pager --plain 2>&1; } > "$O/boot.txt"
cd "$RUN" && OUT=$O bash "$RUN/inside.sh" > "$O/inside.txt" 2>&1; echo $? > "$O/inside.rc"
date +%s.%N > "$RUN/t_done"
journalctl -b --no-pager -o short-monotonic > "$O/journal.txt" 2>&1
systemctl poweroff --no-block
SDEOF
chmod 755 "$RUN"/sd-*.sh
mkdir -p "$RUN/root/etc/systemd/system"
cat > "$RUN/root/etc/systemd/system/sd-driver.service" <<EOU
[Unit]
Description=ewbd systemd harness: runs the test script, then powers off
After=multi-user.target
[Service]
Type=simple
ExecStart=/bin/bash $RUN/sd-driver.sh $RUN
StandardOutput=journal
EOU
# not wanted in a test guest even when not enabled on the host (from the recipe)
MASK="getty@.service serial-getty@.service console-getty.service autovt@.service systemd-timesyncd.service
 e2scrub_reap.service systemd-pstore.service apt-daily.timer apt-daily-upgrade.timer dpkg-db-backup.timer
 e2scrub_all.timer fstrim.timer man-db.timer postgresql.service"
# a host without kmod (.ci/apt-packages.txt has it; a bare pytest run may not): its static device nodes
# unit fails ("Failed to locate executable /bin/kmod") and the boot counts as degraded
command -v kmod >/dev/null || MASK="$MASK kmod-static-nodes.service"
ifs=${SD_IFACES-can0}
date +%s.%N > "$RUN/t_start"
# The guest runs a 200 Hz closed loop and systemd's 2 s watchdog on ONE host CPU: on a loaded host
# (load 7 on 2 cores measured here) it was descheduled for 0.5-2 s at a time, long enough for
# faults and watchdog kills nobody asked for. SD_NICE (default -10; 0 = off) gives it the CPU.
NICE=${SD_NICE--10}; [ "$(id -u)" = 0 ] || NICE=0
timeout -k 5 "${SD_TIMEOUT:-180}" nice -n "$NICE" env LD_LIBRARY_PATH="$CACHE/lib" "$CACHE/linux.uml" \
  umid="ewsd$$" uml_dir="$RUN" mem="${SD_MEM:-1G}" \
  root=/dev/root rootfstype=hostfs rootflags=/ ro ${SD_CONSOLE:+loglevel=6} ${SD_CONSOLE:-quiet} \
  initcall_blacklist=raid6_init,raid6_select_algo seccomp=auto \
  init="$RUN/sd-preinit.sh" sdrun="$RUN" sdmods="$(readlink -f "$CACHE/modules")" sdifs="${ifs// /,}" ${EXTRA:+sdextra="$EXTRA"} \
  sdmask="$(echo $MASK | tr ' ' ',')" systemd.unit=multi-user.target systemd.show_status=1 \
  con=null con0=null,fd:5 ssl=null \
  </dev/null >"$RUN/uml.log" 2>&1 5>"$RUN/console.log"
urc=$?
date +%s.%N > "$RUN/t_end"
t() { [ -s "$RUN/$1" ] && cat "$RUN/$1" || echo 0; }
awk -v s="$(t t_start)" -v i="$(t t_init)" -v y="$(t t_systemd)" -v d="$(t t_driver)" -v n="$(t t_done)" -v e="$(t t_end)" \
  'BEGIN{printf "kernel %.2f\npreinit %.2f\nsystemd_to_multi_user %.2f\ntest %.2f\npoweroff %.2f\ntotal %.2f\n", i-s, y-i, d-y, (n>0?n-d:0), (n>0?e-n:0), e-s}' \
  > "$RUN/out/times.txt"
[ -s "$RUN/preinit-error" ] && echo "with-systemd: preinit: $(cat "$RUN/preinit-error")" >&2
if [ ! -s "$RUN/out/inside.rc" ]; then
  echo "with-systemd: guest ended without a result (uml rc=$urc)" >&2
  tail -n 30 "$RUN/uml.log" "$RUN/console.log" >&2
  exit 125
fi
exit "$(cat "$RUN/out/inside.rc")"
