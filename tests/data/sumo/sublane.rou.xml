<?xml version="1.0" encoding="UTF-8"?>
<!-- The truck T (to be pushed onto the line between lanes 0 and 1) and a faster car behind it in
     each of these lanes. -->
<routes>
    <route id="highway" edges="highway"/>
    <vehicle id="T" type="truck" route="highway" depart="0" departPos="150" departLane="1" departSpeed="20"/>
    <vehicle id="R" type="car" route="highway" depart="0" departPos="60" departLane="0" departSpeed="26"/>
    <vehicle id="L" type="car" route="highway" depart="0" departPos="40" departLane="1" departSpeed="26"/>
</routes>
