# anipose / sleap-anipose test board (board.toml: board_x = 8, board_y = 11): squares, not corners
type: charuco
cols: 8
rows: 11
square_mm: 24
marker_mm: 18.75
dictionary: DICT_4X4_1000
