<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by hand to the FMI 2.0 standard, not by wmr-cosim's build: other variable names,
     other value references, one RK4 step per communication step, a fixed step size. -->
<fmiModelDescription
  fmiVersion="2.0"
  modelName="KinematicCar"
  description="Kinematic bicycle model of a car (rear-axle reference point)"
  guid="{kinematic-car-7d1e4b0a}"
  generationTool="hand-written (tests/fmus/kinematic_car)"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="KinematicCar"
    canHandleVariableCommunicationStepSize="false"
    canNotUseMemoryManagementFunctions="true"/>
  <DefaultExperiment startTime="0" stopTime="20" stepSize="0.001"/>
  <ModelVariables>
    <!-- 1 --><ScalarVariable name="px" valueReference="100" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 2 --><ScalarVariable name="py" valueReference="101" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 3 --><ScalarVariable name="yaw" valueReference="102" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 4 --><ScalarVariable name="steer" valueReference="103" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 5 --><ScalarVariable name="speed" valueReference="200" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <!-- 6 --><ScalarVariable name="steering_rate" valueReference="201" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <!-- 7 --><ScalarVariable name="wheelbase" valueReference="300" causality="parameter" variability="fixed" initial="exact"><Real start="1.0"/></ScalarVariable>
    <!-- 8 --><ScalarVariable name="steer_max" valueReference="301" causality="parameter" variability="fixed" initial="exact"><Real start="1.45"/></ScalarVariable>
    <!-- 9 --><ScalarVariable name="px0" valueReference="302" causality="parameter" variability="fixed" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 10 --><ScalarVariable name="py0" valueReference="303" causality="parameter" variability="fixed" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 11 --><ScalarVariable name="yaw0" valueReference="304" causality="parameter" variability="fixed" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 12 --><ScalarVariable name="steer0" valueReference="305" causality="parameter" variability="fixed" initial="exact"><Real start="0"/></ScalarVariable>
    <!-- 13 --><ScalarVariable name="substeps" valueReference="400" causality="parameter" variability="fixed" initial="exact"><Integer start="1"/></ScalarVariable>
    <!-- 14 --><ScalarVariable name="curvature" valueReference="104" causality="local" variability="continuous" initial="calculated"><Real/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="1"/>
      <Unknown index="2"/>
      <Unknown index="3"/>
      <Unknown index="4"/>
    </Outputs>
  </ModelStructure>
</fmiModelDescription>
