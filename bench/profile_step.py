import sys, cProfile, pstats, time
sys.path.insert(0, "bench"); sys.path.insert(0, ".")
import planner_step as ps
scheme = sys.argv[1]; n = int(sys.argv[2])
region, q, h, R, r, e = ps.make_team(n, scheme)
agents = ps.core_agents(scheme, q, h, R, r, e)
for _ in range(20): ps.core_step(scheme, region, agents)
ts=[]
for _ in range(200):
    t=time.perf_counter(); ps.core_step(scheme, region, agents); ts.append(time.perf_counter()-t)
ts.sort(); print(scheme, n, "min %.3f med %.3f ms" % (ts[0]*1e3, ts[len(ts)//2]*1e3))
if len(sys.argv) > 3:
    pr = cProfile.Profile(); pr.enable()
    for _ in range(100): ps.core_step(scheme, region, agents)
    pr.disable()
    st = pstats.Stats(pr); st.sort_stats(sys.argv[3]).print_stats(35)
