# The paper's CNN (conv 6,8,16,16 of 4x4 + pool, FC 100); only dropout is free ("dropout for regularization").
dropout: 0.2
