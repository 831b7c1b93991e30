type: checkerboard
cols: 9
rows: 6
square_mm: 20
