$schema: "https://json-schema.org/draft/2020-12/schema"
title: experiment.yaml
description: One recording. Paths are relative to the experiment directory.
type: object
additionalProperties: false
required: [fish]
properties:
  fish:
    type: integer
    minimum: 1
    maximum: 10000  # far above any tank tracked (fish100: 100); 10**30 would only fail later
    description: Number of fish in the tank (identities are never created beyond it).
  fps:
    type: number
    exclusiveMinimum: 0
    description: Frame rate, 1/s. Default, the video's own.
  views:
    type: array
    items: {type: string, pattern: "^[A-Za-z0-9_-]+$"}
    minItems: 1
    uniqueItems: true
    description: View names in order (the first one defines the 3D frame). Default, the names found in videos/.
  frame_offset:
    type: object
    description: >-
      Views whose cameras started at different times, view -> the frame of its video that
      is the experiment's frame 0 (e.g. {front: 12}: the front camera started 12 frames
      early). The views are tracked over the frames they share. Default, 0 for every view.
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties: {type: integer, minimum: 0}
  arena:
    type: object
    description: >-
      The tank's outline per view, view -> polygon [[x, y], ...] in the video's pixels
      (>= 3 points), or "auto": the wall of a round arena found in the view's background
      (a circle, by a Hough transform; an error if there is none). Outside it nothing is
      tracked (reflections, hands, a neighbouring tank); overlays draw it. Default, the
      whole image.
    propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
    additionalProperties:
      description: "a polygon [[x, y], ...] of >= 3 points (px), or auto (a round tank)"
      oneOf:
        - type: array
          minItems: 3
          items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
        - const: auto
  board:
    type: object
    additionalProperties: false
    properties:
      name:
        type: string
        pattern: "^[A-Za-z0-9_-]+$"  # a file stem of calib/boards/, never a path out of it
        description: A board defined in calib/boards/NAME.yaml of the project.
      type: {enum: [checkerboard, charuco]}
      cols: {type: integer, minimum: 2}
      rows: {type: integer, minimum: 2}
      square_mm: {type: number, exclusiveMinimum: 0}
      marker_mm: {type: number, exclusiveMinimum: 0}
      dictionary: {type: string}
  interfaces:
    type: object
    description: Flat refracting interfaces per view (used by later stages).
    additionalProperties:
      type: object
      additionalProperties: false
      properties:
        point: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        normal: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
        n_outer: {type: number, default: 1.0}
        n_inner: {type: number, default: 1.333}
        glass_mm: {type: number, minimum: 0, default: 0}
  world:
    type: object
    description: >-
      World frame (mm) of the calibration; default the first view's camera. Either
      references (>= 4 pixel <-> world correspondences per listed view, e.g. tank corners)
      or board_image (stem of a calib/<view>/ image whose board defines origin and axes).
    additionalProperties: false
    minProperties: 1
    maxProperties: 1
    properties:
      references:
        type: object
        minProperties: 1
        additionalProperties:
          type: object
          additionalProperties: false
          required: [pixels, points_mm]
          properties:
            pixels:
              type: array
              minItems: 4
              items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
            points_mm:
              type: array
              minItems: 4
              items: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
      board_image: {type: string, minLength: 1}
  tank_mm:
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 3
    maxItems: 3
    description: Tank size (x, y, z) in mm, informational.
  notes: {type: string}
