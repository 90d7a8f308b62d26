<?xml version="1.0" encoding="UTF-8"?>
<!-- A truck to push along lane 1 of the whole curved road, and a car in lane 0 behind it. -->
<routes>
    <route id="curve" edges="approach arc exit"/>
    <vehicle id="T" type="truck" route="curve" depart="0" departPos="50" departLane="1" departSpeed="25"/>
    <vehicle id="C" type="car" route="curve" depart="0" departPos="10" departLane="0" departSpeed="25"/>
</routes>
