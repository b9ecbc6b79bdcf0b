"""MAVLink links to vehicles: transport, vehicle state, commands, setpoint streaming."""
