<?xml version="1.0" encoding="UTF-8"?>
<!-- quadflow quadrotor FMU (FMI 2.0 co-simulation). Variables, units and value references: fmu/README.md.
     Value references must equal the VR_* defines of src/quadrotor.c and the guid its MODEL_GUID (tests check both). -->
<fmiModelDescription fmiVersion="2.0" modelName="quadflow_quadrotor" guid="{6a3c1f0e-9b7d-4c52-8e21-quadflow-0002}"
  description="Quadrotor rigid-body model of quadflow (world z up, ZYX Euler, body FLU rates), RK4 inside doStep"
  generationTool="quadflow (hand-written C)" version="0.2" license="BSD-3-Clause" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="quadflow_quadrotor" canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true" canNotUseMemoryManagementFunctions="true">
    <SourceFiles>
      <File name="quadrotor.c"/>
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s^2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="rad"><BaseUnit rad="1"/></Unit>
    <Unit name="rad/s"><BaseUnit rad="1" s="-1"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="kg*m^2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N*m"><BaseUnit kg="1" m="2" s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="1/s"><BaseUnit s="-1"/></Unit>
    <Unit name="1"><BaseUnit/></Unit>
  </UnitDefinitions>
  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.01"/>
  <ModelVariables>
    <!-- 1 --><ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="calculated" description="position, world x (z-up world frame)"><Real unit="m"/></ScalarVariable>
    <!-- 2 --><ScalarVariable name="y" valueReference="1" causality="output" variability="continuous" initial="calculated" description="position, world y"><Real unit="m"/></ScalarVariable>
    <!-- 3 --><ScalarVariable name="z" valueReference="2" causality="output" variability="continuous" initial="calculated" description="height, world z (up)"><Real unit="m"/></ScalarVariable>
    <!-- 4 --><ScalarVariable name="vx" valueReference="3" causality="output" variability="continuous" initial="calculated" description="velocity, world x"><Real unit="m/s"/></ScalarVariable>
    <!-- 5 --><ScalarVariable name="vy" valueReference="4" causality="output" variability="continuous" initial="calculated" description="velocity, world y"><Real unit="m/s"/></ScalarVariable>
    <!-- 6 --><ScalarVariable name="vz" valueReference="5" causality="output" variability="continuous" initial="calculated" description="velocity, world z (up)"><Real unit="m/s"/></ScalarVariable>
    <!-- 7 --><ScalarVariable name="phi" valueReference="6" causality="output" variability="continuous" initial="calculated" description="roll (ZYX Euler)"><Real unit="rad"/></ScalarVariable>
    <!-- 8 --><ScalarVariable name="theta" valueReference="7" causality="output" variability="continuous" initial="calculated" description="pitch (ZYX Euler)"><Real unit="rad"/></ScalarVariable>
    <!-- 9 --><ScalarVariable name="psi" valueReference="8" causality="output" variability="continuous" initial="calculated" description="yaw (ZYX Euler)"><Real unit="rad"/></ScalarVariable>
    <!-- 10 --><ScalarVariable name="w1" valueReference="9" causality="output" variability="continuous" initial="calculated" description="body roll rate (FLU)"><Real unit="rad/s"/></ScalarVariable>
    <!-- 11 --><ScalarVariable name="w2" valueReference="10" causality="output" variability="continuous" initial="calculated" description="body pitch rate (FLU)"><Real unit="rad/s"/></ScalarVariable>
    <!-- 12 --><ScalarVariable name="w3" valueReference="11" causality="output" variability="continuous" initial="calculated" description="body yaw rate (FLU)"><Real unit="rad/s"/></ScalarVariable>
    <!-- 13 --><ScalarVariable name="u1" valueReference="12" causality="input" variability="continuous" description="normalised command of motor 1 (not saturated)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 14 --><ScalarVariable name="u2" valueReference="13" causality="input" variability="continuous" description="normalised command of motor 2 (not saturated)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 15 --><ScalarVariable name="u3" valueReference="14" causality="input" variability="continuous" description="normalised command of motor 3 (not saturated)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 16 --><ScalarVariable name="u4" valueReference="15" causality="input" variability="continuous" description="normalised command of motor 4 (not saturated)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 17 --><ScalarVariable name="um1" valueReference="16" causality="output" variability="continuous" initial="calculated" description="command motor 1 actually sees (after the motor lag; = u1 when tau_motor = 0)"><Real unit="1"/></ScalarVariable>
    <!-- 18 --><ScalarVariable name="um2" valueReference="17" causality="output" variability="continuous" initial="calculated" description="command motor 2 actually sees (after the motor lag; = u2 when tau_motor = 0)"><Real unit="1"/></ScalarVariable>
    <!-- 19 --><ScalarVariable name="um3" valueReference="18" causality="output" variability="continuous" initial="calculated" description="command motor 3 actually sees (after the motor lag; = u3 when tau_motor = 0)"><Real unit="1"/></ScalarVariable>
    <!-- 20 --><ScalarVariable name="um4" valueReference="19" causality="output" variability="continuous" initial="calculated" description="command motor 4 actually sees (after the motor lag; = u4 when tau_motor = 0)"><Real unit="1"/></ScalarVariable>
    <!-- 21 --><ScalarVariable name="m" valueReference="20" causality="parameter" variability="fixed" initial="exact" description="mass"><Real unit="kg" start="0.65"/></ScalarVariable>
    <!-- 22 --><ScalarVariable name="d" valueReference="21" causality="parameter" variability="fixed" initial="exact" description="arm length (centre of mass to rotor shaft)"><Real unit="m" start="0.165"/></ScalarVariable>
    <!-- 23 --><ScalarVariable name="Jx" valueReference="22" causality="parameter" variability="fixed" initial="exact" description="roll moment of inertia"><Real unit="kg*m^2" start="0.03"/></ScalarVariable>
    <!-- 24 --><ScalarVariable name="Jy" valueReference="23" causality="parameter" variability="fixed" initial="exact" description="pitch moment of inertia"><Real unit="kg*m^2" start="0.025"/></ScalarVariable>
    <!-- 25 --><ScalarVariable name="Jz" valueReference="24" causality="parameter" variability="fixed" initial="exact" description="yaw moment of inertia"><Real unit="kg*m^2" start="0.045"/></ScalarVariable>
    <!-- 26 --><ScalarVariable name="b" valueReference="25" causality="parameter" variability="fixed" initial="exact" description="thrust of one rotor at full command (F = b u^2)"><Real unit="N" start="3.5"/></ScalarVariable>
    <!-- 27 --><ScalarVariable name="k" valueReference="26" causality="parameter" variability="fixed" initial="exact" description="yaw-torque coefficient (tau_z = k sum yaw_sign u^2)"><Real unit="N*m" start="0.06"/></ScalarVariable>
    <!-- 28 --><ScalarVariable name="gravity" valueReference="27" causality="parameter" variability="fixed" initial="exact" description="gravitational acceleration along world -z"><Real unit="m/s^2" start="9.81"/></ScalarVariable>
    <!-- 29 --><ScalarVariable name="step_size" valueReference="28" causality="parameter" variability="fixed" initial="exact" description="largest internal RK4 substep; doStep uses ceil(H/step_size) equal substeps"><Real unit="s" start="0.001"/></ScalarVariable>
    <!-- 30 --><ScalarVariable name="tau_motor" valueReference="29" causality="parameter" variability="fixed" initial="exact" description="first-order motor lag time constant (0 = off)"><Real unit="s" start="0"/></ScalarVariable>
    <!-- 31 --><ScalarVariable name="drag_x" valueReference="30" causality="parameter" variability="fixed" initial="exact" description="linear drag per unit mass, world x (0 = off)"><Real unit="1/s" start="0"/></ScalarVariable>
    <!-- 32 --><ScalarVariable name="drag_y" valueReference="31" causality="parameter" variability="fixed" initial="exact" description="linear drag per unit mass, world y (0 = off)"><Real unit="1/s" start="0"/></ScalarVariable>
    <!-- 33 --><ScalarVariable name="drag_z" valueReference="32" causality="parameter" variability="fixed" initial="exact" description="linear drag per unit mass, world z (0 = off)"><Real unit="1/s" start="0"/></ScalarVariable>
    <!-- 34 --><ScalarVariable name="z_ground" valueReference="33" causality="parameter" variability="fixed" initial="exact" description="ground height (ground_contact)"><Real unit="m" start="0"/></ScalarVariable>
    <!-- 35 --><ScalarVariable name="xhat1" valueReference="34" causality="parameter" variability="fixed" initial="exact" description="rotor 1 body x position / d (FLU)"><Real unit="1" start="1"/></ScalarVariable>
    <!-- 36 --><ScalarVariable name="xhat2" valueReference="35" causality="parameter" variability="fixed" initial="exact" description="rotor 2 body x position / d (FLU)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 37 --><ScalarVariable name="xhat3" valueReference="36" causality="parameter" variability="fixed" initial="exact" description="rotor 3 body x position / d (FLU)"><Real unit="1" start="-1"/></ScalarVariable>
    <!-- 38 --><ScalarVariable name="xhat4" valueReference="37" causality="parameter" variability="fixed" initial="exact" description="rotor 4 body x position / d (FLU)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 39 --><ScalarVariable name="yhat1" valueReference="38" causality="parameter" variability="fixed" initial="exact" description="rotor 1 body y position / d (FLU)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 40 --><ScalarVariable name="yhat2" valueReference="39" causality="parameter" variability="fixed" initial="exact" description="rotor 2 body y position / d (FLU)"><Real unit="1" start="1"/></ScalarVariable>
    <!-- 41 --><ScalarVariable name="yhat3" valueReference="40" causality="parameter" variability="fixed" initial="exact" description="rotor 3 body y position / d (FLU)"><Real unit="1" start="0"/></ScalarVariable>
    <!-- 42 --><ScalarVariable name="yhat4" valueReference="41" causality="parameter" variability="fixed" initial="exact" description="rotor 4 body y position / d (FLU)"><Real unit="1" start="-1"/></ScalarVariable>
    <!-- 43 --><ScalarVariable name="yaw_sign1" valueReference="42" causality="parameter" variability="fixed" initial="exact" description="rotor 1 reaction-torque sign about body +z: +1 clockwise seen from above, -1 counter-clockwise"><Real unit="1" start="1"/></ScalarVariable>
    <!-- 44 --><ScalarVariable name="yaw_sign2" valueReference="43" causality="parameter" variability="fixed" initial="exact" description="rotor 2 reaction-torque sign about body +z: +1 clockwise seen from above, -1 counter-clockwise"><Real unit="1" start="-1"/></ScalarVariable>
    <!-- 45 --><ScalarVariable name="yaw_sign3" valueReference="44" causality="parameter" variability="fixed" initial="exact" description="rotor 3 reaction-torque sign about body +z: +1 clockwise seen from above, -1 counter-clockwise"><Real unit="1" start="1"/></ScalarVariable>
    <!-- 46 --><ScalarVariable name="yaw_sign4" valueReference="45" causality="parameter" variability="fixed" initial="exact" description="rotor 4 reaction-torque sign about body +z: +1 clockwise seen from above, -1 counter-clockwise"><Real unit="1" start="-1"/></ScalarVariable>
    <!-- 47 --><ScalarVariable name="x_0" valueReference="46" causality="parameter" variability="fixed" initial="exact" description="initial x"><Real unit="m" start="0"/></ScalarVariable>
    <!-- 48 --><ScalarVariable name="y_0" valueReference="47" causality="parameter" variability="fixed" initial="exact" description="initial y"><Real unit="m" start="0"/></ScalarVariable>
    <!-- 49 --><ScalarVariable name="z_0" valueReference="48" causality="parameter" variability="fixed" initial="exact" description="initial z"><Real unit="m" start="0"/></ScalarVariable>
    <!-- 50 --><ScalarVariable name="vx_0" valueReference="49" causality="parameter" variability="fixed" initial="exact" description="initial vx"><Real unit="m/s" start="0"/></ScalarVariable>
    <!-- 51 --><ScalarVariable name="vy_0" valueReference="50" causality="parameter" variability="fixed" initial="exact" description="initial vy"><Real unit="m/s" start="0"/></ScalarVariable>
    <!-- 52 --><ScalarVariable name="vz_0" valueReference="51" causality="parameter" variability="fixed" initial="exact" description="initial vz"><Real unit="m/s" start="0"/></ScalarVariable>
    <!-- 53 --><ScalarVariable name="phi_0" valueReference="52" causality="parameter" variability="fixed" initial="exact" description="initial phi"><Real unit="rad" start="0"/></ScalarVariable>
    <!-- 54 --><ScalarVariable name="theta_0" valueReference="53" causality="parameter" variability="fixed" initial="exact" description="initial theta"><Real unit="rad" start="0"/></ScalarVariable>
    <!-- 55 --><ScalarVariable name="psi_0" valueReference="54" causality="parameter" variability="fixed" initial="exact" description="initial psi"><Real unit="rad" start="0"/></ScalarVariable>
    <!-- 56 --><ScalarVariable name="w1_0" valueReference="55" causality="parameter" variability="fixed" initial="exact" description="initial w1"><Real unit="rad/s" start="0"/></ScalarVariable>
    <!-- 57 --><ScalarVariable name="w2_0" valueReference="56" causality="parameter" variability="fixed" initial="exact" description="initial w2"><Real unit="rad/s" start="0"/></ScalarVariable>
    <!-- 58 --><ScalarVariable name="w3_0" valueReference="57" causality="parameter" variability="fixed" initial="exact" description="initial w3"><Real unit="rad/s" start="0"/></ScalarVariable>
    <!-- 59 --><ScalarVariable name="small_angle" valueReference="0" causality="parameter" variability="fixed" initial="exact" description="use M(alpha) = I instead of the full Euler-rate matrix"><Boolean start="false"/></ScalarVariable>
    <!-- 60 --><ScalarVariable name="ground_contact" valueReference="1" causality="parameter" variability="fixed" initial="exact" description="flat ground at z_ground that the vehicle cannot pass through"><Boolean start="true"/></ScalarVariable>
    <!-- 61 --><ScalarVariable name="on_ground" valueReference="2" causality="output" variability="discrete" initial="calculated" description="the vehicle rests on the ground"><Boolean/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="1" dependencies=""/>
      <Unknown index="2" dependencies=""/>
      <Unknown index="3" dependencies=""/>
      <Unknown index="4" dependencies=""/>
      <Unknown index="5" dependencies=""/>
      <Unknown index="6" dependencies=""/>
      <Unknown index="7" dependencies=""/>
      <Unknown index="8" dependencies=""/>
      <Unknown index="9" dependencies=""/>
      <Unknown index="10" dependencies=""/>
      <Unknown index="11" dependencies=""/>
      <Unknown index="12" dependencies=""/>
      <Unknown index="17" dependencies=""/>
      <Unknown index="18" dependencies=""/>
      <Unknown index="19" dependencies=""/>
      <Unknown index="20" dependencies=""/>
      <Unknown index="61" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="1"/>
      <Unknown index="2"/>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
      <Unknown index="6"/>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="10"/>
      <Unknown index="11"/>
      <Unknown index="12"/>
      <Unknown index="17"/>
      <Unknown index="18"/>
      <Unknown index="19"/>
      <Unknown index="20"/>
      <Unknown index="61"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
