"""Robot physics, pure and deterministic: parameters, the full model (1)-(3),
RK4 integration under zero-order-hold torque, disturbance ε_k and encoder model."""
