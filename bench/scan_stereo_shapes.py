import numpy as np, math, sys, dataclasses
from core.muscle_ring import load_rig3d
from core.rod3d import Statics3D, MuscleLayout3D
from core.target3d import bend_pressures
from core.devices.stereo import StereoRenderer
from core.vision.estimator3d import StereoStateEstimator
from core.vision.stereo_camera import PinholeCamera
from core.devices.base import Frame
rig0=load_rig3d('rigs/sim_ring3.toml'); lay=MuscleLayout3D.from_rig(rig0)
st=Statics3D(rig0, lay, slack_muscles=False)
shapes=[]
for mag in (1.5e3,3e3,5e3):
  for d in range(0,360,30):
    p=bend_pressures(rig0,lay,[(math.radians(d),mag)]); shapes.append((mag,d,st.solve(p)))
def pair(rig, half, elev, dist=0.7, tz=0.12, az0=180.0):
    c=rig.camera; tgt=np.array([0,0,tz]); out=[]
    for a in (az0-half, az0+half):
        a=math.radians(a); e=math.radians(elev)
        eye=tgt+dist*np.array([math.cos(a)*math.cos(e), math.sin(a)*math.cos(e), -math.sin(e)])
        out.append(PinholeCamera.looking_at(eye,tgt,c.focal_px,c.width_px,c.height_px,(-0.05,0.02,0,0,0)))
    return tuple(out)
for diam in (0.012, 0.015):
  rig=rig0.replace(camera=dataclasses.replace(rig0.camera, marker_diameter_m=diam))
  for half,elev in [(40,0),(45,0),(45,20),(45,-20)]:
    cams=pair(rig,half,elev); ren=StereoRenderer(rig,cams); est=StereoStateEstimator(rig,cams)
    bad=[(m/1e3,d) for m,d,sh in shapes if not est.estimate(Frame(ren.render(sh.rotations),0.0,0)).valid]
    print(diam,half,elev,len(bad),'of',len(shapes),'invalid', bad[:10], flush=True)
