#!/usr/bin/env bash
# Print the path of the newest installed Debian kernel image that ships the vcan module.
# (The host's own kernel has no SocketCAN; the guest boots this one instead.)
set -euo pipefail
best=
for image in /boot/vmlinuz-*; do
    [[ -e $image ]] || continue
    version=${image#/boot/vmlinuz-}
    if find "/lib/modules/$version" -name 'vcan.ko*' 2>/dev/null | grep -q .; then
        best=$image  # the glob sorts ascending, so the last match is the newest
    fi
done
if [[ -z $best ]]; then
    echo "find-kernel: no /boot/vmlinuz-* with a vcan module under /lib/modules; run .ci/vcan/setup.sh" >&2
    exit 1
fi
echo "$best"
