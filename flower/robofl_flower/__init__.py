"""robofl as a Flower app: a ClientApp that trains a robofl client's round and a
ServerApp that drives ``robofl server``'s round loop, both calling robofl's Rust core."""
