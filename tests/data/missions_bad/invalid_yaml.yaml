name: bad
vehicles: [1, 2
