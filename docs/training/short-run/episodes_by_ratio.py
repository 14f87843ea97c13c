import json,collections,sys
ev=[json.loads(l) for l in open(sys.argv[1]) if '"event":"episode"' in l]
t0=min(e['unix_s'] for e in ev)
print('episodes',len(ev),'span_min',round((max(e['unix_s'] for e in ev)-t0)/60,1))
for actor in (0,1):
    g=[e for e in ev if e['actor_id']==actor]
    print('actor',actor,'epsilon',round(g[0]['epsilon'],4),'episodes',len(g))
    for lo,hi in ((0,10),(10,20),(20,40)):
        d=collections.defaultdict(list)
        for e in g:
            m=(e['unix_s']-t0)/60
            if lo<=m<hi: d[e['ratio']].append(e['accumulated_outflow'])
        print(f'  min {lo}-{hi}:', {k:(round(sum(v)/len(v)),len(v)) for k,v in sorted(d.items())})
