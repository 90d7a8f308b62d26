<?xml version="1.0" encoding="UTF-8"?>
<!-- The truck T changes from lane 1 to lane 2 (pushed); F comes from behind in lane 2, G follows
     T in lane 1. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="T" type="truck" route="highway" depart="0" departPos="100" departLane="1" departSpeed="20"/>
    <vehicle id="F" type="car" route="highway" depart="0" departPos="50" departLane="2" departSpeed="22"/>
    <vehicle id="G" type="car" route="highway" depart="0" departPos="60" departLane="1" departSpeed="20"/>
</routes>
