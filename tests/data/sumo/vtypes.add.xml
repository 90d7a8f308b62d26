<?xml version="1.0" encoding="UTF-8"?>
<!-- Deterministic drivers (sigma = 0, no speed spread) so that the tests are exact. -->
<additional>
    <vType id="truck" vClass="truck" length="12.0" width="2.55" minGap="2.5" maxSpeed="30.0"
           accel="1.5" decel="4.0" emergencyDecel="9.0" sigma="0" speedDev="0"/>
    <vType id="car" vClass="passenger" length="4.5" width="1.8" minGap="2.0" maxSpeed="36.0"
           accel="2.6" decel="4.5" sigma="0" speedDev="0"/>
</additional>
