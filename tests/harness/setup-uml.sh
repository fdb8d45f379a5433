#!/bin/bash
# ewbd test harness: fetch a User-Mode-Linux kernel with CAN modules (vcan, can-raw,
# can-bcm) into a per-user cache. Used by with-vcan.sh and tests/harness/vcan.py.
#
# Adapted from the measured recipe in shared/vcan-uml/setup-uml.sh (the project's
# shared "vcan on a kernel without CAN" reference); the facts below come from it.
#
# Why these packages: Debian bookworm's user-mode-linux (6.1) and trixie's (6.12)
# panic on AMX/AVX-512 hosts ("ptrace set fp regs failed, errno = 14"); Debian sid's
# user-mode-linux (7.2um1, kernel 7.2.7) works. It needs GLIBC_2.38 (bookworm has
# 2.36), so trixie's libc6 is unpacked beside it. Both come from Debian's archive with
# `apt-get download` through a private sources list: the system's apt configuration
# is not touched. Idempotent; ~7 s and ~15 MB on first use, ~0 s after (cached).
#
# Knobs: VCAN_UML_CACHE (default ${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-vcan-uml),
#        VCAN_UML_SUITE (default sid: pin another suite if a future sid kernel breaks),
#        VCAN_UML_MIRROR (default: the first .../debian mirror in this machine's apt sources),
#        VCAN_UML_LDLINK (path of the short ld.so symlink, see below).
set -euo pipefail
CACHE=${VCAN_UML_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-vcan-uml}
ready() { [ -x "$CACHE/linux.uml" ] && [ -e "$CACHE/modules/kernel/drivers/net/can/vcan.ko" ] && [ -s "$CACHE/interp" ]; }
ready && exit 0
die() { echo "setup-uml: $*" >&2; exit 1; }
[ "$(uname -m)" = x86_64 ] || die "user-mode kernel recipe is for x86_64 hosts only (this is $(uname -m))"
for t in apt-get dpkg-deb flock tar md5sum perl; do
  command -v "$t" >/dev/null || die "'$t' not found (the user-mode kernel is fetched with Debian's apt tools)"
done
KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
[ -r "$KEYRING" ] || die "$KEYRING missing (install debian-archive-keyring)"
# one setup at a time: a second caller waits, then finds the cache ready
mkdir -p "$(dirname "$CACHE")"
exec 9>"$CACHE.lock"; flock 9
ready && exit 0
rm -rf "$CACHE"; mkdir -p "$CACHE/apt/lists/partial" "$CACHE/apt/archives/partial" "$CACHE/debs" "$CACHE/x"
# The Debian mirror this machine already uses (from its own apt sources), unless given.
MIRROR=${VCAN_UML_MIRROR:-$(grep -hoE '^(URIs:|deb) +[^ ]+/debian( |$)' /etc/apt/sources.list.d/*.sources /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
  | awk '{print $2}' | head -n 1 || true)}
[ -n "$MIRROR" ] || die "no Debian mirror found in the apt sources; set VCAN_UML_MIRROR"
SUITE=${VCAN_UML_SUITE:-sid}
{ printf 'deb [signed-by=%s] %s %s main\n' "$KEYRING" "$MIRROR" "$SUITE"
  [ "$SUITE" = trixie ] || printf 'deb [signed-by=%s] %s %s main\n' "$KEYRING" "$MIRROR" trixie; } > "$CACHE/apt/sources.list"
APTO=(-o "Dir::Etc::SourceList=$CACHE/apt/sources.list" -o Dir::Etc::SourceParts=/nonexistent
      -o "Dir::State::Lists=$CACHE/apt/lists" -o "Dir::Cache=$CACHE/apt"
      -o APT::Sandbox::User=root -q)
apt-get "${APTO[@]}" update >"$CACHE/apt-update.log" 2>&1 \
  || die "apt-get update of $MIRROR ($SUITE, trixie) failed: $(grep -E '^(E|W):' "$CACHE/apt-update.log" | head -n 3 | tr '\n' ' ')"
# apt-get update exits 0 when a mirror cannot be reached (it only warns)
compgen -G "$CACHE/apt/lists/*_Packages*" >/dev/null \
  || die "apt-get update of $MIRROR ($SUITE, trixie) fetched no package lists: $(grep -E '^(E|W):' "$CACHE/apt-update.log" | head -n 2 | tr '\n' ' ')"
cd "$CACHE/debs"
apt-get "${APTO[@]}" download "user-mode-linux/$SUITE" "libc6/trixie" >"$CACHE/apt-download.log" 2>&1 \
  || die "apt-get download user-mode-linux/$SUITE libc6/trixie failed: $(grep -E '^(E|W):' "$CACHE/apt-download.log" | head -n 3 | tr '\n' ' ')"
dpkg-deb --fsys-tarfile user-mode-linux_*.deb | tar -x -C "$CACHE/x" --wildcards \
  './usr/bin/linux.uml' './usr/lib/uml/modules/*/kernel/net/can/*' './usr/lib/uml/modules/*/kernel/drivers/net/can/*'
dpkg-deb --fsys-tarfile libc6_*.deb | tar -x -C "$CACHE/x" \
  './usr/lib/x86_64-linux-gnu/libc.so.6' './usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2'
ls "$CACHE/debs" > "$CACHE/versions.txt"
KVER=$(ls "$CACHE/x/usr/lib/uml/modules/" | head -1)
[ -n "$KVER" ] || die "no kernel modules in the user-mode-linux package"
ln -sfn "$CACHE/x/usr/lib/uml/modules/$KVER" "$CACHE/modules"
ln -sfn "$CACHE/x/usr/lib/x86_64-linux-gnu" "$CACHE/lib"
# Point PT_INTERP at the newer ld.so (in-place edit, no size change). Running
# "ld.so linux.uml" instead breaks UML's memory layout detection ("Too few
# physical memory!"). The new path must fit in the original
# "/lib64/ld-linux-x86-64.so.2" (27 characters + NUL): $CACHE/ld.so if short enough,
# else a symlink in /tmp (re-pointed by with-vcan.sh on every run).
cp "$CACHE/x/usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2" "$CACHE/ld.so"
INTERP="$CACHE/ld.so"; [ ${#INTERP} -le 27 ] || INTERP=${VCAN_UML_LDLINK:-/tmp/.uml-ld-$(printf '%s' "$CACHE" | md5sum | cut -c1-8)}
[ ${#INTERP} -le 27 ] || die "interpreter path $INTERP is longer than 27 characters"
printf '%s' "$INTERP" > "$CACHE/interp"
# perl (perl-base is Essential in Debian) rather than python3, which may be a shim
perl -e '
  my ($src, $dst, $new) = @ARGV;
  open(my $in, "<:raw", $src) or die "$src: $!\n"; local $/; my $b = <$in>; close $in;
  my $old = "/lib64/ld-linux-x86-64.so.2\0";
  my $off = index($b, $old);
  die "interpreter string not found\n" if $off <= 0;
  die "new interpreter path too long\n" if length($new) >= length($old);
  substr($b, $off, length($old)) = $new . ("\0" x (length($old) - length($new)));
  open(my $out, ">:raw", $dst) or die "$dst: $!\n"; print $out $b; close $out or die "$dst: $!\n";
' "$CACHE/x/usr/bin/linux.uml" "$CACHE/linux.uml.tmp" "$INTERP"
rm -rf "$CACHE/apt" "$CACHE/debs" "$CACHE/x/usr/bin"
chmod +x "$CACHE/linux.uml.tmp"; mv "$CACHE/linux.uml.tmp" "$CACHE/linux.uml"
echo "with-vcan: UML kernel $KVER ready in $CACHE ($(tr '\n' ' ' < "$CACHE/versions.txt"))" >&2
