<?xml version="1.0" encoding="UTF-8" standalone="no" ?>
<Camera name="View_001">
  <Geometry width="768" height="576" ncx="576" nfx="576" dx="0.00807" dy="0.00806" dpx="0.00807" dpy="0.00806"/>
  <Intrinsic focal="5.56" kappa1="0.005" cx="324.36" cy="282.73" sx="1.0"/>
  <Extrinsic tx="-4.54" ty="26.51" tz="17636.97" rx="1.90" ry="-0.52" rz="-2.15"/>
</Camera>