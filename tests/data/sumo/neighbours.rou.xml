<?xml version="1.0" encoding="UTF-8"?>
<!-- The truck T in lane 1; A ahead of it and B behind it in lane 2; R ahead in lane 0. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="T" type="truck" route="highway" depart="0" departPos="100" departLane="1" departSpeed="20"/>
    <vehicle id="A" type="car" route="highway" depart="0" departPos="130" departLane="2" departSpeed="20"/>
    <vehicle id="B" type="car" route="highway" depart="0" departPos="70" departLane="2" departSpeed="20"/>
    <vehicle id="R" type="car" route="highway" depart="0" departPos="150" departLane="0" departSpeed="20"/>
</routes>
