#!/usr/bin/env bash
# A sweep's saved state (experiments.sweep --state DIR) carried between GPU machines in parts,
# since what one call carries is bounded (64 MiB with the tree and the wheels):
#   state_carry.sh pack DIR OUT [PART_BYTES]   # OUT/<name>.tgz.part{aa,ab,...} and OUT/<name>.tgz.sha256
#   state_carry.sh unpack IN ROOT              # into ROOT (the sweep's parent folder, /tmp on the device)
# pack: DIR as one gzipped tar (its folder name kept), split into parts of at most PART_BYTES
# (default 15,000,000) and a manifest: the sha256 of every part.
# unpack: copies IN's parts and manifests into ROOT/.state_in, where they accumulate over calls,
# so the parts of one state may come in several calls (a call carrying half of them, the next
# the rest beside the wheels). A group whose manifest lists parts not all there yet waits
# (reported); once all are there and every checksum matches, it is unpacked into ROOT, keeping
# files already there (tar --skip-old-files: a state newer than the carried one stays), once per
# manifest. A group without a manifest (archives packed before manifests) is unpacked as it comes.
set -u
die() { echo "state_carry: $*" >&2; exit 2; }
case "${1:-}" in
  pack)
    [ $# -ge 3 ] || die "usage: state_carry.sh pack DIR OUT [PART_BYTES]"
    src=${2%/}; out=$3; bytes=${4:-15000000}; name=$(basename "$src")
    [ -d "$src" ] || die "pack: $src is not a folder"
    mkdir -p "$out" || exit 1
    rm -f "$out/$name.tgz.part"* "$out/$name.tgz.sha256"
    (cd "$(dirname "$src")" && tar czf - "$name") | split -b "$bytes" - "$out/$name.tgz.part" || exit 1
    (cd "$out" && sha256sum "$name.tgz.part"* > "$name.tgz.sha256") || exit 1
    echo "packed $name: $(wc -l < "$out/$name.tgz.sha256") parts in $out"
    ;;
  unpack)
    [ $# -eq 3 ] || die "usage: state_carry.sh unpack IN ROOT"
    in=$2; root=$3; staging=$root/.state_in
    [ -d "$in" ] || die "unpack: $in is not a folder"
    mkdir -p "$staging" || exit 1
    cp -f "$in"/*.tgz "$in"/*.tgz.part* "$in"/*.tgz.sha256 "$staging"/ 2>/dev/null
    for archive in $(ls "$staging" | sed -n 's/\(\.tgz\)\(\.part.*\|\.sha256\)\{0,1\}$/\1/p' | sort -u); do
      if [ -f "$staging/$archive.sha256" ]; then
        # the marker holds the manifest it unpacked: a later state of the same name unpacks too
        cmp -s "$staging/$archive.sha256" "$staging/$archive.unpacked" && { echo "already unpacked $archive"; continue; }
        listed=$(wc -l < "$staging/$archive.sha256")
        present=$(awk '{print $2}' "$staging/$archive.sha256" | while read -r part; do
          [ -f "$staging/$part" ] && echo "$part"; done | wc -l)
        if [ "$present" -lt "$listed" ]; then echo "waiting for $archive: $present of $listed parts"; continue; fi
        (cd "$staging" && sha256sum --quiet -c "$archive.sha256") || die "unpack: $archive: a part does not match its checksum"
        parts=$(awk '{print $2}' "$staging/$archive.sha256")
      else
        parts=$(cd "$staging" && ls "$archive"*)  # no manifest: unpacked as it comes, every call
      fi
      (cd "$staging" && cat $parts) | tar xzf - -C "$root" --skip-old-files || die "unpack: $archive did not unpack"
      [ -f "$staging/$archive.sha256" ] && cp "$staging/$archive.sha256" "$staging/$archive.unpacked"
      echo "unpacked $archive"
    done
    ;;
  *) die "usage: state_carry.sh pack DIR OUT [PART_BYTES] | unpack IN ROOT" ;;
esac
