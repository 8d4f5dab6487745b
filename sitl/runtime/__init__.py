"""The runtime floor: the simulation of a fleet, the real-time loop, logging, scenario,
vehicle and scenery files, trim. Built on ``sitl.physics``; below the bridges."""
