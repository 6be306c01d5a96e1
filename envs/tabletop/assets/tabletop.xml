<!-- Tabletop pushing board in Language Table's frame (x in [0.15, 0.60], y in [-0.3048, 0.3048]).
     Motion is planar: every body moves on slide-x / slide-y (/ hinge-z) joints, so collision is
     circle-circle in the plane (spheres), the cheapest and most robust pair MJX has. The rendered
     shapes (cube, moon) are drawn by envs.render from the poses; collision stays a circle.
     Euler + CG + sparse jacobian: no LAPACK call, which is what made MJX hang on CPU. -->
<mujoco model="tabletop">
  <option timestep="0.02" integrator="Euler" solver="CG" jacobian="sparse" iterations="8"
          ls_iterations="8" gravity="0 0 0">
    <flag gravity="disable"/>
  </option>
  <asset>
    <!-- MuJoCo's own viewers and mjx.ray read materials; the project's renderer is envs.render. -->
    <material name="block" rgba="0.8 0.8 0.8 1"/>
    <material name="pusher" rgba="1 1 1 1"/>
  </asset>
  <default>
    <geom condim="3" friction="0.4 0.005 0.0001" solref="0.02 1" solimp="0.9 0.95 0.001"/>
    <default class="block">
      <geom type="sphere" size="0.03" mass="0.1" material="block" contype="1" conaffinity="3"/>
      <joint damping="2.0" frictionloss="0.05" armature="0.001"/>
    </default>
    <default class="wall">
      <geom type="plane" size="0 0 1" contype="2" conaffinity="0" rgba="0.35 0.35 0.35 1"/>
    </default>
  </default>
  <worldbody>
    <!-- Walls just outside the board; planes collide with spheres in MJX. -->
    <geom class="wall" name="wall_near" pos="0.15 0 0.02" zaxis="1 0 0"/>
    <geom class="wall" name="wall_far" pos="0.60 0 0.02" zaxis="-1 0 0"/>
    <geom class="wall" name="wall_right" pos="0.375 -0.3048 0.02" zaxis="0 1 0"/>
    <geom class="wall" name="wall_left" pos="0.375 0.3048 0.02" zaxis="0 -1 0"/>
    <body name="pusher" pos="0 0 0.02">
      <joint name="pusher_x" type="slide" axis="1 0 0" damping="0" armature="0.01"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" damping="0" armature="0.01"/>
      <geom name="pusher" type="sphere" size="0.012" mass="1.0" material="pusher" contype="1" conaffinity="1"/>
    </body>
    <body name="block0" pos="0 0 0.02" childclass="block"><joint name="b0x" type="slide" axis="1 0 0"/><joint name="b0y" type="slide" axis="0 1 0"/><joint name="b0r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block0"/></body>
    <body name="block1" pos="0 0 0.02" childclass="block"><joint name="b1x" type="slide" axis="1 0 0"/><joint name="b1y" type="slide" axis="0 1 0"/><joint name="b1r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block1"/></body>
    <body name="block2" pos="0 0 0.02" childclass="block"><joint name="b2x" type="slide" axis="1 0 0"/><joint name="b2y" type="slide" axis="0 1 0"/><joint name="b2r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block2"/></body>
    <body name="block3" pos="0 0 0.02" childclass="block"><joint name="b3x" type="slide" axis="1 0 0"/><joint name="b3y" type="slide" axis="0 1 0"/><joint name="b3r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block3"/></body>
    <body name="block4" pos="0 0 0.02" childclass="block"><joint name="b4x" type="slide" axis="1 0 0"/><joint name="b4y" type="slide" axis="0 1 0"/><joint name="b4r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block4"/></body>
    <body name="block5" pos="0 0 0.02" childclass="block"><joint name="b5x" type="slide" axis="1 0 0"/><joint name="b5y" type="slide" axis="0 1 0"/><joint name="b5r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block5"/></body>
    <body name="block6" pos="0 0 0.02" childclass="block"><joint name="b6x" type="slide" axis="1 0 0"/><joint name="b6y" type="slide" axis="0 1 0"/><joint name="b6r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block6"/></body>
    <body name="block7" pos="0 0 0.02" childclass="block"><joint name="b7x" type="slide" axis="1 0 0"/><joint name="b7y" type="slide" axis="0 1 0"/><joint name="b7r" type="hinge" axis="0 0 1" damping="0.0005" frictionloss="0.00002"/><geom name="block7"/></body>
  </worldbody>
  <actuator>
    <position name="pusher_x" joint="pusher_x" kp="400" kv="40" ctrlrange="0.11 0.64" ctrllimited="true" forcerange="-3 3" forcelimited="true"/>
    <position name="pusher_y" joint="pusher_y" kp="400" kv="40" ctrlrange="-0.3448 0.3448" ctrllimited="true" forcerange="-3 3" forcelimited="true"/>
  </actuator>
</mujoco>
