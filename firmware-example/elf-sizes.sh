#!/usr/bin/env bash
# Prints the flash and RAM use of a firmware ELF from its section headers (readelf reads
# any ELF, so no ARM binutils are needed). Flash counts the vectors, code, rodata, the
# embedded blob and frame (section .assets, which the AN547 map puts in its QSPI flash), the
# load image of the hot kernels copied to the ITCM at boot (.itcm) and the .data image.
#   usage: elf-sizes.sh FIRMWARE.elf
set -euo pipefail
ELF="$1"
sections="$(readelf -S -W "$ELF" | sed -n 's/^ *\[ *[0-9]*\] *//p')"
sz() {
    local hex
    hex="$(awk -v s="$1" '$1 == s { print $5 }' <<<"$sections" | head -n1)"
    echo $((16#${hex:-0}))
}
addr() { awk -v s="$1" '$1 == s { print "0x" $3 }' <<<"$sections" | head -n1; }
VEC=$(sz .vector_table) TEXT=$(sz .text) RODATA=$(sz .rodata) DATA=$(sz .data)
ASSETS=$(sz .assets) BSS=$(sz .bss) UNINIT=$(sz .uninit) ITCM=$(sz .itcm)
echo "flash: $((VEC + TEXT + RODATA + ASSETS + ITCM + DATA)) bytes (vectors + text $((VEC + TEXT)), rodata $RODATA, assets (blob + frame) $ASSETS, itcm image $ITCM, data image $DATA)"
echo "ram (static): $((DATA + BSS + UNINIT)) bytes (.data $DATA, .bss $BSS at $(addr .bss), .uninit $UNINIT)"
