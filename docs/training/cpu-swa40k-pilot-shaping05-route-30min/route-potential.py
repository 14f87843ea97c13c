#!/usr/bin/env python3
"""Both shaping potentials (divided by beta) on an HRI map, from the paper's far start along the
pilot's route: the cell's gain per second over 1 - gamma, and the discounted gains of the cells
the pilot's route enters. A transcription of sim/src/pilot.rs (nearest-cell fill, Dijkstra on
each cell's regret, the best neighbouring pair) for reading the figures in README.md; ties may
break differently from the Rust code.

    python3 docs/training/cpu-swa40k-pilot-shaping05-route-30min/route-potential.py 2-1 1-1-stride4
(from the project's root; each argument a folder under docs/hri/)."""
import csv, heapq, sys
W,H=21,41  # the robot's grid, 0.2 m cells
SECONDS=400  # the maps' episodes (meta.txt)
def load(path):
    rows=list(csv.DictReader(open(path)))
    base=float([r for r in rows if r['x']=='none'][0]['mean'])
    pts=[(round(float(r['x'])/0.2),round(float(r['y'])/0.2),(float(r['mean'])-base)/SECONDS) for r in rows if r['x']!='none']
    g={}
    for gx in range(W):
        for gy in range(H):
            best=min(pts,key=lambda p:(p[0]-gx)**2+(p[1]-gy)**2)
            g[(gx,gy)]=best[2]
    return g
def route(g,gamma=0.99):
    best=-1e9;pair=None
    for (x,y),s in g.items():
        for n in [(x+1,y),(x,y+1)]:
            if n in g and (s+g[n])/2>best: best=(s+g[n])/2;pair=((x,y),n)
    top=max(g.values())
    cost={c:float('inf') for c in g}; nxt={}
    h=[]
    for c in pair: cost[c]=0; heapq.heappush(h,(0,c))
    while h:
        c,(x,y)=heapq.heappop(h)
        if c>cost[(x,y)]: continue
        enter=top-g[(x,y)]+1e-9
        for dx,dy in [(0,1),(0,-1),(1,0),(-1,0)]:
            p=(x-dx,y-dy)
            if p in g and c+enter<cost[p]: cost[p]=c+enter; nxt[p]=(x,y); heapq.heappush(h,(c+enter,p))
    nxt[pair[0]]=pair[1]; nxt[pair[1]]=pair[0]
    v={c:0 for c in g}
    for _ in range(2100): v={c:g[nxt[c]]+gamma*v[nxt[c]] for c in g}
    return v,pair,nxt
for m in sys.argv[1:]:
    g=load(f'docs/hri/{m}/map.csv'); v,pair,nxt=route(g)
    print(m,'pair',[(a*0.2,b*0.2) for a,b in pair])
    for name,(x,y) in [('far start',(3.4,7.4)),('near start',(0.4,2.0)),('wall (0,5.6)',(0,5.6)),('(1.2,4.2)',(1.2,4.2)),('best pair',(pair[0][0]*0.2,pair[0][1]*0.2))]:
        c=(round(x/0.2),round(y/0.2))
        print(f'  {name:14s} gain/s {g[c]:+.3f}  cell Φ/β {g[c]/0.01:7.1f}  route Φ/β {v[c]:7.1f}')
    # walk from far start: cell potential along the route
    c=(17,37); path=[c]
    for _ in range(60):
        c=nxt[c]; path.append(c)
    print('  route from far start:', ' '.join(f'({a*0.2:.1f},{b*0.2:.1f})' for a,b in path[:40:4]))
    print('  cell Φ/β along it:', ' '.join(f'{g[c]/0.01:.0f}' for c in path[:40:4]))
    print('  route Φ/β along it:', ' '.join(f'{v[c]:.0f}' for c in path[:40:4]))
