#!/usr/bin/env python3
"""Sums prof.c's per-block instruction counts per function of ELF (arm-none-eabi-nm symbols).

Usage: by_function.py ELF LOG [N]   prints the total and the N (default 15) costliest functions.
"""
import sys, subprocess, bisect, collections
elf, log = sys.argv[1], sys.argv[2]
syms=[]
for l in subprocess.run(['arm-none-eabi-nm','-S','-C','--defined-only',elf],capture_output=True,text=True).stdout.splitlines():
    parts=l.split(' ',3)
    if len(parts)==4 and parts[2] in 'tTwW':
        syms.append((int(parts[0],16)&~1,int(parts[1],16),parts[3]))
syms.sort()
starts=[s[0] for s in syms]
tot=collections.Counter()
for l in open(log):
    p=l.split()
    if len(p)!=2: continue
    try: a=int(p[0],16); c=int(p[1])
    except: continue
    i=bisect.bisect_right(starts,a)-1
    name = syms[i][2] if i>=0 and a < syms[i][0]+syms[i][1] else '?'
    tot[name[:110]]+=c
s=sum(tot.values()); print('total',s)
for n,c in tot.most_common(int(sys.argv[3]) if len(sys.argv)>3 else 15): print(f'{c:>12} {n}')
