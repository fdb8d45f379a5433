#!/bin/bash
# ewbd test harness: fetch what a User-Mode-Linux guest needs to boot the host's own systemd as
# PID 1 (used by with-systemd.sh and tests/harness/systemd.py). Once per cache, ~11 s, ~30 MB.
#
# Adapted from the measured recipe shared/systemd-uml/with-systemd.sh (its setup()); the facts:
# - sid's user-mode-linux (7.2um1): bookworm's and trixie's UML kernels panic on this CPU's AMX
#   state; it needs glibc >= 2.38, hence trixie's libc6 beside it (LD_LIBRARY_PATH of the UML
#   process only) and PT_INTERP rewritten in place (ld.so as a launcher breaks UML's memory layout
#   detection), to a path of at most 27 characters.
# - besides the CAN modules: overlay (the guest's root is an overlay over the host's /), autofs
#   (systemd mounts binfmt_misc/proc-sys-fs through it) and binfmt_misc.
# - udev at exactly the host's systemd version (they share libsystemd-shared): a host whose
#   systemd is installed without udev (containers) gets it unpacked into the guest's overlay only.
# The system's apt configuration is not touched (private sources list and state in the cache).
#
# Knobs: SD_UML_CACHE (default ${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-systemd-uml),
#        SD_UML_MIRROR (default: the first .../debian mirror in this machine's apt sources).
set -euo pipefail
CACHE=${SD_UML_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-systemd-uml}
die() { echo "setup-systemd-uml: $*" >&2; exit 1; }
command -v dpkg-query >/dev/null || die "dpkg-query not found (a Debian-family host is needed)"
HOST_SD=$(dpkg-query -W -f='${Version}' systemd 2>/dev/null) || die "the host has no systemd package (apt-get install systemd)"
udev_ok() { [ -e /lib/systemd/systemd-udevd ] || [ "$(cat "$CACHE/udev-version" 2>/dev/null)" = "$HOST_SD" ]; }
ready() { [ -x "$CACHE/linux.uml" ] && [ -s "$CACHE/interp" ] && [ -e "$CACHE/modules/kernel/fs/overlayfs/overlay.ko" ] && udev_ok; }
ready && exit 0
[ "$(uname -m)" = x86_64 ] || die "the user-mode kernel recipe is for x86_64 hosts only (this is $(uname -m))"
for t in apt-get dpkg-deb flock tar md5sum perl; do command -v "$t" >/dev/null || die "'$t' not found"; done
KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
[ -r "$KEYRING" ] || die "$KEYRING missing (install debian-archive-keyring)"
mkdir -p "$(dirname "$CACHE")"
exec 9>"$CACHE.lock"; flock 9        # one setup at a time: a second caller waits, then finds it ready
ready && exit 0
A=$CACHE/apt
rm -rf "$A" "$CACHE/x" "$CACHE/udev-root"; mkdir -p "$A/lists/partial" "$A/archives/partial" "$A/debs" "$CACHE/x"
M=${SD_UML_MIRROR:-$(grep -hoE '^(URIs:|deb) +[^ ]+/debian( |$)' /etc/apt/sources.list.d/*.sources /etc/apt/sources.list \
  /etc/apt/sources.list.d/*.list 2>/dev/null | awk '{print $2}' | head -n 1 || true)}
[ -n "$M" ] || die "no Debian mirror found in the apt sources; set SD_UML_MIRROR"
S=$(. /etc/os-release; echo "${VERSION_CODENAME:-bookworm}")
{ printf 'deb [signed-by=%s] %s %s main\n' "$KEYRING" "$M" sid "$KEYRING" "$M" trixie "$KEYRING" "$M" "$S" "$KEYRING" "$M" "$S-updates"
  printf 'deb [signed-by=%s] %s %s main\n' "$KEYRING" "${M%/debian}/debian-security" "$S-security"; } > "$A/sources.list"
O=(-o "Dir::Etc::SourceList=$A/sources.list" -o Dir::Etc::SourceParts=/nonexistent -o "Dir::State::Lists=$A/lists"
   -o "Dir::Cache=$A" -o APT::Sandbox::User=root -q)
apt-get "${O[@]}" update >"$A/update.log" 2>&1 || die "apt-get update failed: $(grep -E '^(E|W):' "$A/update.log" | head -n 3 | tr '\n' ' ')"
compgen -G "$A/lists/*_Packages*" >/dev/null || die "apt-get update fetched no package lists: $(grep -E '^(E|W):' "$A/update.log" | head -n 2 | tr '\n' ' ')"
(cd "$A/debs" && apt-get "${O[@]}" download user-mode-linux/sid libc6/trixie) >"$A/dl.log" 2>&1 \
  || die "apt-get download user-mode-linux/sid libc6/trixie failed: $(grep -E '^(E|W):' "$A/dl.log" | head -n 3 | tr '\n' ' ')"
if [ ! -e /lib/systemd/systemd-udevd ]; then
  (cd "$A/debs" && apt-get "${O[@]}" download "udev=$HOST_SD") >>"$A/dl.log" 2>&1 \
    || die "no udev $HOST_SD in the archive (it must equal the host's systemd version): $(grep -E '^E:' "$A/dl.log" | head -n 2 | tr '\n' ' ')"
fi
dpkg-deb --fsys-tarfile "$A"/debs/user-mode-linux_*.deb | tar -x -C "$CACHE/x" --wildcards ./usr/bin/linux.uml \
  './usr/lib/uml/modules/*/modules.*' './usr/lib/uml/modules/*/kernel/net/can/*' './usr/lib/uml/modules/*/kernel/drivers/net/can/*' \
  './usr/lib/uml/modules/*/kernel/fs/overlayfs/*' './usr/lib/uml/modules/*/kernel/fs/autofs/*' './usr/lib/uml/modules/*/kernel/fs/binfmt_misc.ko'
dpkg-deb --fsys-tarfile "$A"/debs/libc6_*.deb | tar -x -C "$CACHE/x" ./usr/lib/x86_64-linux-gnu/libc.so.6 ./usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2
if compgen -G "$A/debs/udev_*.deb" >/dev/null; then   # unpacked for the guest's overlay only; /lib -> /usr/lib (merged /usr)
  mkdir -p "$CACHE/udev-root"; dpkg-deb -x "$A"/debs/udev_*.deb "$CACHE/udev-root"
  for d in lib bin sbin; do
    if [ -d "$CACHE/udev-root/$d" ] && [ ! -L "$CACHE/udev-root/$d" ]; then
      mkdir -p "$CACHE/udev-root/usr/$d"; cp -a "$CACHE/udev-root/$d/." "$CACHE/udev-root/usr/$d/"; rm -rf "${CACHE:?}/udev-root/$d"
    fi
  done
  printf %s "$HOST_SD" > "$CACHE/udev-version"
fi
ls "$A/debs" > "$CACHE/versions.txt"
KV=$(ls "$CACHE/x/usr/lib/uml/modules/" | head -1); [ -n "$KV" ] || die "no kernel modules in the user-mode-linux package"
ln -sfn "$CACHE/x/usr/lib/uml/modules/$KV" "$CACHE/modules"; ln -sfn "$CACHE/x/usr/lib/x86_64-linux-gnu" "$CACHE/lib"
cp "$CACHE/x/usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2" "$CACHE/ld.so"
I="$CACHE/ld.so"; [ ${#I} -le 27 ] || I=/tmp/.ewsd-ld-$(printf %s "$CACHE" | md5sum | cut -c1-8)
printf %s "$I" > "$CACHE/interp"
perl -e 'my ($s,$d,$n)=@ARGV; open(my $i,"<:raw",$s) or die "$s: $!\n"; local $/; my $b=<$i>; my $o="/lib64/ld-linux-x86-64.so.2\0";
  my $f=index($b,$o); die "interpreter string not found\n" if $f<=0; substr($b,$f,length $o)=$n.("\0" x (length($o)-length $n));
  open(my $w,">:raw",$d) or die "$d: $!\n"; print $w $b; close $w or die "$d: $!\n"' "$CACHE/x/usr/bin/linux.uml" "$CACHE/linux.uml.tmp" "$I"
rm -rf "$A" "$CACHE/x/usr/bin"; chmod +x "$CACHE/linux.uml.tmp"; mv "$CACHE/linux.uml.tmp" "$CACHE/linux.uml"
echo "setup-systemd-uml: UML kernel $KV ready in $CACHE ($(tr '\n' ' ' < "$CACHE/versions.txt"))" >&2
