<?xml version="1.0" encoding="utf-8"?>
<!-- hpga_fast Mug-in-drawer task: a mug built from primitive geoms (written for this project).
     Body origin = centre of the mug (height 0.07 m, outer radius 0.033 m); +x points at the
     handle, whose outer side is 0.0565 m from the axis. Twelve wall boxes make a dodecagonal
     shell, so the gripper pads meet a flat face when they close perpendicular to the handle.
     The walls carry the contacts with the support (box-box contacts give a stable multi-point
     footprint); a cylinder 2 mm above the support closes the bottom; three capsules make the
     handle. -->
<mujoco model="mug">
  <worldbody>
    <body>
      <body name="object">
        <geom name="bottom" type="cylinder" group="0" pos="0 0 -0.029" size="0.031 0.004" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall0" type="box" group="0" pos="0.03050 0.00000 0" quat="1.00000 0 0 0.00000" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall1" type="box" group="0" pos="0.02641 0.01525 0" quat="0.96593 0 0 0.25882" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall2" type="box" group="0" pos="0.01525 0.02641 0" quat="0.86603 0 0 0.50000" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall3" type="box" group="0" pos="0.00000 0.03050 0" quat="0.70711 0 0 0.70711" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall4" type="box" group="0" pos="-0.01525 0.02641 0" quat="0.50000 0 0 0.86603" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall5" type="box" group="0" pos="-0.02641 0.01525 0" quat="0.25882 0 0 0.96593" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall6" type="box" group="0" pos="-0.03050 0.00000 0" quat="0.00000 0 0 1.00000" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall7" type="box" group="0" pos="-0.02641 -0.01525 0" quat="-0.25882 0 0 0.96593" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall8" type="box" group="0" pos="-0.01525 -0.02641 0" quat="-0.50000 0 0 0.86603" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall9" type="box" group="0" pos="-0.00000 -0.03050 0" quat="-0.70711 0 0 0.70711" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall10" type="box" group="0" pos="0.01525 -0.02641 0" quat="-0.86603 0 0 0.50000" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="wall11" type="box" group="0" pos="0.02641 -0.01525 0" quat="-0.96593 0 0 0.25882" size="0.0025 0.0093 0.035" rgba="0.85 0.85 0.9 1" friction="1.2 0.01 0.0002" condim="4" density="900"/>
        <geom name="handle_top" type="capsule" group="0" fromto="0.031 0 0.017 0.052 0 0.017" size="0.0045" rgba="0.2 0.35 0.7 1" density="900"/>
        <geom name="handle_bot" type="capsule" group="0" fromto="0.031 0 -0.017 0.052 0 -0.017" size="0.0045" rgba="0.2 0.35 0.7 1" density="900"/>
        <geom name="handle_bar" type="capsule" group="0" fromto="0.052 0 -0.017 0.052 0 0.017" size="0.0045" rgba="0.2 0.35 0.7 1" density="900"/>
      </body>
      <site name="bottom_site" pos="0 0 -0.035" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 0.035" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="0.057 0 0" rgba="0 0 0 0" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
