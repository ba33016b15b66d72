name: random
size: 100000
