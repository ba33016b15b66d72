name: mountaincar
id: MountainCar-v0
episodes: 400     # as in the paper's figure
