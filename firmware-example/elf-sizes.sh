#!/usr/bin/env bash
# Prints the flash and RAM use of a firmware ELF from its section headers (readelf reads
# any ELF, so no ARM binutils are needed).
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
BSS=$(sz .bss) UNINIT=$(sz .uninit)
echo "flash: $((VEC + TEXT + RODATA + DATA)) bytes (vectors + text $((VEC + TEXT)), rodata $RODATA, data image $DATA)"
echo "ram (static): $((DATA + BSS + UNINIT)) bytes (.data $DATA, .bss $BSS at $(addr .bss), .uninit $UNINIT)"
