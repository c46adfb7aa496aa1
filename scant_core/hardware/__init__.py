"""Scanner hardware: Tic stepper drivers, cameras, the three-axis scanner."""
