#!/usr/bin/env bash
# Builds an OCI image of simgap without pulling any base image: a minimal Debian 12 root
# file system made from Debian's packages (debootstrap, with Mesa's lavapipe Vulkan driver),
# the release binary in /usr/local/bin, the shipped scenes and textures in /opt/simgap,
# assembled into an OCI layout with umoci and written as one tar:
#
#     sudo deploy/image/build.sh [OUT_DIR]     # → OUT_DIR/simgap-<version>.oci.tar (default target/image)
#
# Needs root (debootstrap), debootstrap and umoci (`apt-get install debootstrap umoci`), a
# Debian mirror ($DEBIAN_MIRROR, default http://deb.debian.org/debian) and a release build
# (`cargo build --release`). Load and push it with skopeo or podman, e.g.
#     skopeo copy oci-archive:target/image/simgap-0.1.0.oci.tar docker://registry.example.com/simgap:0.1.0
#     podman load -i target/image/simgap-0.1.0.oci.tar
# Nothing is written to OUT_DIR until the image is complete.
set -euo pipefail
cd "$(dirname "$0")/../.."
out_dir=${1:-target/image}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -n1)
binary=target/release/simgap

fail() { echo "deploy/image/build.sh: $*" >&2; exit 1; }
[ "$(id -u)" = 0 ] || fail "needs root (debootstrap builds the root file system): run it with sudo"
for tool in debootstrap umoci tar; do
    command -v "$tool" >/dev/null || fail "\`$tool\` is not installed (apt-get install debootstrap umoci)"
done
[ -x "$binary" ] || fail "$binary is missing: run \`cargo build --release\` first"
[ -n "$version" ] || fail "no version in Cargo.toml"

work=$(mktemp -d "${TMPDIR:-/tmp}/simgap-image.XXXXXX")
trap 'rm -rf "$work"' EXIT
echo "simgap image: Debian 12 root file system from $mirror (a few minutes)" >&2
debootstrap --variant=minbase --include=mesa-vulkan-drivers,libvulkan1,ca-certificates \
    bookworm "$work/rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 ||
    { tail -n 20 "$work/debootstrap.log" >&2; fail "debootstrap failed (its log above)"; }
# Nothing the image does not need: package caches and documentation.
rm -rf "$work/rootfs/var/cache/apt/archives/"*.deb "$work/rootfs/var/lib/apt/lists/"* \
    "$work/rootfs/usr/share/doc/"* "$work/rootfs/usr/share/man/"*
install -D -m 0755 "$binary" "$work/rootfs/usr/local/bin/simgap"
mkdir -p "$work/rootfs/opt/simgap"
cp -r scenes textures "$work/rootfs/opt/simgap/"

echo "simgap image: OCI layout (umoci)" >&2
tag="$version"
umoci init --layout "$work/oci"
umoci new --image "$work/oci:$tag"
umoci unpack --image "$work/oci:$tag" "$work/bundle" >/dev/null
rm -rf "$work/bundle/rootfs"
mv "$work/rootfs" "$work/bundle/rootfs"
umoci repack --image "$work/oci:$tag" "$work/bundle"
umoci config --image "$work/oci:$tag" \
    --config.entrypoint /usr/local/bin/simgap \
    --config.env XDG_RUNTIME_DIR=/tmp \
    --config.workingdir /opt/simgap \
    --author "simgap deploy/image/build.sh" \
    --config.label "org.opencontainers.image.version=$version" \
    --config.label "org.opencontainers.image.title=simgap"
umoci gc --layout "$work/oci"

mkdir -p "$out_dir"
tar -C "$work/oci" -cf "$work/simgap-$version.oci.tar" .
mv "$work/simgap-$version.oci.tar" "$out_dir/simgap-$version.oci.tar"
echo "written: $out_dir/simgap-$version.oci.tar (tag $tag, $(du -h "$out_dir/simgap-$version.oci.tar" | cut -f1))"
