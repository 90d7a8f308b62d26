<?xml version="1.0" encoding="UTF-8"?>
<!-- A truck to push in lane 1 and two cars elsewhere. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="T" type="truck" route="highway" depart="0" departPos="100" departLane="1" departSpeed="20"/>
    <vehicle id="C0" type="car" route="highway" depart="0" departPos="400" departLane="0" departSpeed="25"/>
    <vehicle id="C2" type="car" route="highway" depart="0" departPos="20" departLane="2" departSpeed="25"/>
</routes>
