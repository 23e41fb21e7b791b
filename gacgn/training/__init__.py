"""Training the networks (gacgn-train). Imports every layer below it."""
