<?xml version="1.0" encoding="utf-8"?>
<!-- hpga_fast Mug-in-drawer task: a low cabinet with one drawer (written for this project).
     Frame: origin at the centre of the footprint on the support surface, z up; the drawer opens
     along -x (towards the robot when the cabinet is placed unrotated). The slide joint's
     position is the opening in metres: 0 = closed, 0.16 = fully open.
     Cabinet cavity: x in [-0.110, 0.098], y in [-0.098, 0.098], z in [0.012, 0.113].
     Drawer interior (drawer frame, equal to the cabinet frame when closed):
     x in [-0.110, 0.082], y in [-0.084, 0.084], bottom surface at z = 0.022, walls up to 0.075.
     Drawer geoms never collide with the carcass: the carcass is welded to the world, so MuJoCo's
     parent-child filter does not apply, and the contype/conaffinity bits do it instead (carcass
     4/1, drawer 2/1, everything else in robosuite 1/1: carcass and drawer each collide with
     robot, mug and table but not with each other). The joint limits hold the drawer in place and
     its damping and frictionloss stand in for the runners. -->
<mujoco model="cabinet">
  <worldbody>
    <body>
      <body name="object">
        <geom contype="4" conaffinity="1" name="carcass_bottom" type="box" group="0" pos="0 0 0.006" size="0.11 0.11 0.006" rgba="0.55 0.4 0.28 1" density="500"/>
        <geom contype="4" conaffinity="1" name="carcass_left" type="box" group="0" pos="0 0.104 0.0625" size="0.11 0.006 0.0625" rgba="0.55 0.4 0.28 1" density="500"/>
        <geom contype="4" conaffinity="1" name="carcass_right" type="box" group="0" pos="0 -0.104 0.0625" size="0.11 0.006 0.0625" rgba="0.55 0.4 0.28 1" density="500"/>
        <geom contype="4" conaffinity="1" name="carcass_back" type="box" group="0" pos="0.104 0 0.0625" size="0.006 0.11 0.0625" rgba="0.55 0.4 0.28 1" density="500"/>
        <geom contype="4" conaffinity="1" name="carcass_top" type="box" group="0" pos="0 0 0.119" size="0.11 0.11 0.006" rgba="0.55 0.4 0.28 1" density="500"/>
        <body name="drawer" pos="0 0 0">
          <joint name="slide" type="slide" axis="-1 0 0" range="0 0.16" limited="true" damping="8" frictionloss="1" armature="0.02"/>
          <geom contype="2" conaffinity="1" name="drawer_front" type="box" group="0" pos="-0.116 0 0.067" size="0.006 0.11 0.052" rgba="0.75 0.6 0.42 1" friction="1 0.005 0.0001" density="400"/>
          <geom contype="2" conaffinity="1" name="drawer_bottom" type="box" group="0" pos="-0.01 0 0.018" size="0.1 0.092 0.004" rgba="0.75 0.6 0.42 1" friction="1 0.005 0.0001" density="400"/>
          <geom contype="2" conaffinity="1" name="drawer_left" type="box" group="0" pos="-0.01 0.088 0.0485" size="0.1 0.004 0.0265" rgba="0.75 0.6 0.42 1" density="400"/>
          <geom contype="2" conaffinity="1" name="drawer_right" type="box" group="0" pos="-0.01 -0.088 0.0485" size="0.1 0.004 0.0265" rgba="0.75 0.6 0.42 1" density="400"/>
          <geom contype="2" conaffinity="1" name="drawer_back" type="box" group="0" pos="0.086 0 0.0485" size="0.004 0.084 0.0265" rgba="0.75 0.6 0.42 1" density="400"/>
          <!-- centre of the drawer's inner bottom surface: the reference of the success check -->
          <site name="inner_bottom" pos="-0.014 0 0.022" size="0.004" rgba="0 1 0 0"/>
          <body name="handle" pos="-0.150 0 0.075">
            <geom contype="2" conaffinity="1" name="handle_bar" type="capsule" group="0" fromto="0 -0.05 0 0 0.05 0" size="0.007" rgba="0.7 0.7 0.72 1" friction="1 0.005 0.0001" density="2000"/>
            <geom contype="2" conaffinity="1" name="handle_left" type="box" group="0" pos="0.014 0.045 0" size="0.014 0.005 0.005" rgba="0.7 0.7 0.72 1" density="2000"/>
            <geom contype="2" conaffinity="1" name="handle_right" type="box" group="0" pos="0.014 -0.045 0" size="0.014 0.005 0.005" rgba="0.7 0.7 0.72 1" density="2000"/>
          </body>
        </body>
      </body>
      <site name="bottom_site" pos="0 0 0" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 0.125" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="0.11 0.11 0" rgba="0 0 0 0" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
