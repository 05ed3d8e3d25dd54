#!/usr/bin/env python3
"""How the vehicle followed the pilot's setpoints, from one flight log (.tlog).

For yaw rate, roll and pitch: the delay (0-475 ms, 25 ms steps) at which the flight
controller's ATTITUDE best correlates with the pilot's SET_ATTITUDE_TARGET, that correlation,
the gain (slope) and the RMS error at that delay, from the first commanded yaw on.

    python tools/attitude_tracking.py flightlogs/ardupilot_*.tlog
"""
import math, sys
import numpy as np
from pymavlink import mavutil
if len(sys.argv) != 2:
    sys.exit(__doc__)
f=sys.argv[1]
m=mavutil.mavlink_connection(f, dialect='ardupilotmega')
sp=None; t0=None; hist=[]
while True:
    msg=m.recv_match(type=['ATTITUDE','SET_ATTITUDE_TARGET'])
    if msg is None: break
    if msg.get_type()=='SET_ATTITUDE_TARGET':
        sp=msg
        if t0 is None and abs(msg.body_yaw_rate)>0.01: t0=msg.time_boot_ms
        continue
    if t0 is None or sp is None: continue
    w,x,y,z=sp.q
    r=math.atan2(2*(w*x+y*z),1-2*(x*x+y*y)); p=math.asin(max(-1,min(1,2*(w*y-z*x))))
    hist.append((msg.time_boot_ms, sp.body_yaw_rate, msg.yawspeed, r, msg.roll, p, msg.pitch))
h=np.array(hist); t=h[:,0]
for name,(ci_,ai_) in {'yaw rate':(1,2),'roll':(3,4),'pitch':(5,6)}.items():
    c=h[:,ci_]; a=h[:,ai_]
    best=max(((np.corrcoef(np.interp(t-lag,t,c),a)[0,1],lag) for lag in range(0,500,25)))
    ci=np.interp(t-best[1],t,c)
    print(f"{name}: best lag {best[1]} ms corr {best[0]:.3f} gain {np.polyfit(ci,a,1)[0]:.2f} rms {np.degrees(np.sqrt(np.mean((ci-a)**2))):.2f} deg(/s)")
