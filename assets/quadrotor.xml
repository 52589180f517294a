<!--
  drsil-mj: the rigid-body quadrotor of the paper's case study (Section IV), as a MuJoCo model.

  One rigid body on a free joint. Its mass and inertia are the paper's defaults (1 kg,
  J = diag(0.01, 0.01, 0.02) kg m^2) and are OVERWRITTEN by the loader
  (drsil_mj/plant/quadrotor_model.py) from the run's UAVConfig, together with gravity, the physics
  timestep, the integrator and the actuator ranges (MujocoConfig), and the task markers (TaskConfig),
  so that the linear and the rigid-body plant can never disagree. Open this file in MuJoCo's viewer
  as it is to see the defaults.

  Actuation: four "general" actuators with unit gain on the site "imu" at the centre of mass, so
  that ctrl is the physical input: the collective thrust (N) along body z and the roll, pitch and
  yaw moments (N m) about body x, y, z. No actuator dynamics (the paper's model has none).
  Control ranges (defaults, for a 1 kg X-frame with 0.2 m arms and four rotors of 4.9 N maximum thrust):
    thrust   [0, 19.62] N      thrust-to-weight 2 (MujocoConfig.thrust_to_weight); rotors cannot push down;
    roll     [-1.4, 1.4] N m   +-2.45 N about hover on each rotor, at 0.2 m / sqrt(2) from the roll and
    pitch    [-1.4, 1.4] N m   pitch axes: 4 x 2.45 N x 0.1414 m = 1.39 N m (MujocoConfig.max_roll_pitch_moment);
    yaw      [-1.0, 1.0] N m   MujocoConfig.max_yaw_moment. Rotor drag torque gives a real airframe of this
                               size ~0.2-0.5 N m; 1 N m covers the paper's epistemic yaw disturbance
                               (L H_psi up to 2 x 10 x 0.05 = 1 N m): under the paper's uncertainty the
                               expert then clips yaw in < 1% of physics steps (counted), not constantly.
  The low-level LQR (u = -K x + L d + m g e_thrust) is applied by the plant every physics step and
  clipped to these ranges; clipping events are counted (MujocoPlant.info()).

  No fluid drag (density = viscosity = 0; MujocoConfig.air_density turns it on). The floor
  collides with one frame-sized box; every other geom of the body is visual only and massless
  (inertiafromgeom="false": the inertia is the <inertial> element alone).

  Scene for offscreen rendering (offscreen buffer up to 1920 x 1080): a floor, a skybox, two lights,
  the cameras "top_down" (4.2 m above the origin, x right, y up) and "chase" (trackcom, behind and
  above the body, looking towards +x +y where the unsafe region is),
  the reference circle (radius 0.8 m at 1 m altitude) as a ring of thin capsules, and the unsafe
  half-planes x > 0.8 and y > 0.8 as translucent red floor patches and walls, all collision-free
  (contype = conaffinity = 0) in geom group 2. Body visuals are group 1 (red rotors at the front,
  +x), the collision box group 3 and the site group 4 (both hidden by default).
-->
<mujoco model="drsil_quadrotor">
  <compiler angle="degree" inertiafromgeom="false" autolimits="true"/>

  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81" density="0" viscosity="0"/>

  <visual>
    <global offwidth="1920" offheight="1080" azimuth="-135" elevation="-25"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="50"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.1 0.15 0.25" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.26 0.28 0.30" width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="12 12" reflectance="0.05"/>
    <material name="frame" rgba="0.15 0.15 0.17 1"/>
    <material name="motor" rgba="0.55 0.55 0.6 1"/>
    <material name="prop_front" rgba="0.9 0.25 0.2 0.45"/>
    <material name="prop_back" rgba="0.85 0.85 0.9 0.45"/>
    <material name="circle" rgba="0.1 0.85 0.3 0.7"/>
    <material name="unsafe_floor" rgba="0.9 0.1 0.1 0.3"/>
    <material name="unsafe_wall" rgba="0.9 0.1 0.1 0.12"/>
  </asset>

  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="2" mass="0"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 6" dir="0.3 0.2 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <light name="fill" directional="true" pos="0 0 6" dir="-0.3 -0.4 -1" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="1"/>

    <camera name="top_down" pos="0 0 4.2" xyaxes="1 0 0 0 1 0" fovy="45"/>

    <!-- Reference circle: 64 capsules of half-length R tan(pi / 64) around the z axis. -->
    <frame name="reference_circle">
      <replicate count="64" euler="0 0 5.625">
        <geom name="reference_circle_" class="marker" type="capsule" size="0.006"
              fromto="0.8 -0.0393 1.0 0.8 0.0393 1.0" material="circle"/>
      </replicate>
    </frame>

    <!-- Unsafe half-planes {x > 0.8} and {y > 0.8}: a floor patch and a wall at the boundary each. -->
    <geom name="unsafe_0_floor" class="marker" type="box" pos="1.9 0 0.002" size="1.1 3 0.001" material="unsafe_floor"/>
    <geom name="unsafe_0_wall" class="marker" type="box" pos="0.8 0 1.0" size="0.002 3 1.0" material="unsafe_wall"/>
    <geom name="unsafe_1_floor" class="marker" type="box" pos="0 1.9 0.002" size="3 1.1 0.001" material="unsafe_floor"/>
    <geom name="unsafe_1_wall" class="marker" type="box" pos="0 0.8 1.0" size="3 0.002 1.0" material="unsafe_wall"/>

    <body name="quadrotor" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>
      <site name="imu" pos="0 0 0" size="0.01" group="4"/>
      <camera name="chase" mode="trackcom" pos="-1.5 -1.5 0.9" xyaxes="0.7071 -0.7071 0 0.2762 0.2762 0.9206" fovy="55"/>

      <!-- The one collision geom: the frame's footprint (massless: the inertia is the <inertial> above). -->
      <geom name="collision" type="box" size="0.17 0.17 0.03" mass="0" contype="1" conaffinity="1" group="3" rgba="0 0 0 0"/>

      <!-- Visual-only, massless geometry: hub, X arms (0.2 m), motors, rotor discs (front pair red). -->
      <geom name="hub" class="visual" type="box" size="0.05 0.05 0.02" material="frame"/>
      <geom name="arm_front_left" class="visual" type="capsule" size="0.008" fromto="0 0 0 0.1414 0.1414 0" material="frame"/>
      <geom name="arm_front_right" class="visual" type="capsule" size="0.008" fromto="0 0 0 0.1414 -0.1414 0" material="frame"/>
      <geom name="arm_back_left" class="visual" type="capsule" size="0.008" fromto="0 0 0 -0.1414 0.1414 0" material="frame"/>
      <geom name="arm_back_right" class="visual" type="capsule" size="0.008" fromto="0 0 0 -0.1414 -0.1414 0" material="frame"/>
      <geom name="motor_front_left" class="visual" type="cylinder" size="0.014 0.014" pos="0.1414 0.1414 0.01" material="motor"/>
      <geom name="motor_front_right" class="visual" type="cylinder" size="0.014 0.014" pos="0.1414 -0.1414 0.01" material="motor"/>
      <geom name="motor_back_left" class="visual" type="cylinder" size="0.014 0.014" pos="-0.1414 0.1414 0.01" material="motor"/>
      <geom name="motor_back_right" class="visual" type="cylinder" size="0.014 0.014" pos="-0.1414 -0.1414 0.01" material="motor"/>
      <geom name="rotor_front_left" class="visual" type="cylinder" size="0.11 0.002" pos="0.1414 0.1414 0.026" material="prop_front"/>
      <geom name="rotor_front_right" class="visual" type="cylinder" size="0.11 0.002" pos="0.1414 -0.1414 0.026" material="prop_front"/>
      <geom name="rotor_back_left" class="visual" type="cylinder" size="0.11 0.002" pos="-0.1414 0.1414 0.026" material="prop_back"/>
      <geom name="rotor_back_right" class="visual" type="cylinder" size="0.11 0.002" pos="-0.1414 -0.1414 0.026" material="prop_back"/>
    </body>
  </worldbody>

  <actuator>
    <general name="thrust" site="imu" gear="0 0 1 0 0 0" ctrlrange="0 19.62"/>
    <general name="roll" site="imu" gear="0 0 0 1 0 0" ctrlrange="-1.4 1.4"/>
    <general name="pitch" site="imu" gear="0 0 0 0 1 0" ctrlrange="-1.4 1.4"/>
    <general name="yaw" site="imu" gear="0 0 0 0 0 1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
