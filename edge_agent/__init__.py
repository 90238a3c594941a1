"""The edge agent on the OR cart: camera, codec, inference client, safety supervisor, kinematics and
the CANopen master. It never imports torch, the model server or the simulator."""
