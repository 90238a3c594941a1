"""The model server on the GPU box: engine, backends, Zenoh and HTTP front ends."""
