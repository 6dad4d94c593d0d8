#!/usr/bin/env python3
"""Import circles among the modules of runtime/src (file by file: `crate::` and
`super::` paths outside tests and comments; a module naming its own parent is
not counted, the parent declares it). Prints the modules and each circle; exit 1
when there is one.

    scripts/module-cycles.py
"""
import re,glob,os,collections,sys
os.chdir(os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
root='runtime/src'
files={}
for f in glob.glob(root+'/**/*.rs',recursive=True):
    rel=os.path.relpath(f,root)[:-3].split('/')
    if rel[-1]=='mod': rel=rel[:-1]
    if rel in (['lib'],['main']): continue
    files[tuple(rel)]=f
def resolve(parts):
    for n in range(len(parts),0,-1):
        if tuple(parts[:n]) in files: return tuple(parts[:n])
g=collections.defaultdict(set)
for mod,f in files.items():
    txt=open(f).read().split('#[cfg(test)]')[0]
    txt='\n'.join(l for l in txt.split('\n') if not l.strip().startswith('//'))
    txt=re.sub(r'"(\\.|[^"\\])*"','""',txt)
    isdir=f.endswith('mod.rs')
    for m in re.finditer(r'\b(crate|super)((?:::\w+)+)',txt):
        parts=m.group(2).split('::')[1:]
        if m.group(1)=='crate': base=[]
        else:
            base=list(mod) if isdir else list(mod[:-1])
            base=base[:-1] if isdir else base
            # super from file a/b.rs -> a ; from a/b/mod.rs -> a
            base=list(mod[:-1])
        # handle super::super
        while parts and parts[0]=='super':
            base=base[:-1]; parts=parts[1:]
        t=resolve(base+parts)
        if t and t!=mod and not (len(t)<len(mod) and mod[:len(t)]==t):
            g[mod].add(t)
idx={};low={};st=[];on=set();res=[];c=[0]
sys.setrecursionlimit(10000)
def sc(v):
    idx[v]=low[v]=c[0];c[0]+=1;st.append(v);on.add(v)
    for w in g.get(v,()):
        if w not in idx: sc(w);low[v]=min(low[v],low[w])
        elif w in on: low[v]=min(low[v],idx[w])
    if low[v]==idx[v]:
        comp=[]
        while True:
            w=st.pop();on.discard(w);comp.append(w)
            if w==v:break
        if len(comp)>1: res.append(comp)
for v in list(g):
    if v not in idx: sc(v)
print(len(files), "modules;", len(res), "import circles")
for comp in res:
    print('  ', ' <-> '.join('::'.join(x) for x in comp))
sys.exit(1 if res else 0)
