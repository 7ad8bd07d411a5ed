image: apartment.pgm
mode: trinary
resolution: 0.05
origin: [0.0, 0.0, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
mapkit:
  generate:
    rooms: 5
    seed: 3
    size_m: [12.0, 16.0]
    resolution_m: 0.05
    wall_thickness_m: 0.1
    door_width_m: 0.9
