<?xml version="1.0" encoding="UTF-8"?>
<!-- The truck T behind the car S, which stands in lane 1 (a stop) with its front at 300 m. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="T" type="truck" route="highway" depart="0" departPos="100" departLane="1" departSpeed="20"/>
    <vehicle id="S" type="car" route="highway" depart="0" departPos="300" departLane="1" departSpeed="0">
        <stop lane="highway_1" endPos="300" duration="1000"/>
    </vehicle>
</routes>
