"""What the edge agent, the model server and the operator tools share."""
