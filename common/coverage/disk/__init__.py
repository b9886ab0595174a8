"""The disk schemes (power, AWGV): cells and laws by the polar envelope engine."""
