"""gRPC adapter of the GACGN planner: decode -> call gacgn -> encode. No model or geometry logic here."""
