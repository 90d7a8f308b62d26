<?xml version="1.0" encoding="UTF-8"?>
<!-- E reaches the end of the network within 2 s; X is removed by the test; K stays. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="E" type="car" route="highway" depart="0" departPos="5960" departLane="0" departSpeed="30"/>
    <vehicle id="X" type="car" route="highway" depart="0" departPos="300" departLane="1" departSpeed="20"/>
    <vehicle id="K" type="car" route="highway" depart="0" departPos="100" departLane="2" departSpeed="20"/>
    <vehicle id="LATE" type="car" route="highway" depart="1.0" departPos="50" departLane="0" departSpeed="20"/>
</routes>
