$schema: "https://json-schema.org/draft/2020-12/schema"
title: zf3d workflow configuration
description: Validated by the Snakefile with snakemake.utils.validate; defaults are filled in here.
type: object
additionalProperties: false
properties:
  experiments:
    description: >-
      Experiment directories (each holding experiment.yaml), or one folder whose
      subfolders with an experiment.yaml are experiments. A string or a list.
    type: [string, array]
    items: {type: string}
    default: examples
  results:
    type: string
    description: Output root; each experiment writes results/<name>/.
    default: results
  outdir:
    type: string
    description: Used by `zf3d run`; a single experiment writes straight into this folder.
  calibrate:
    type: object
    default: {}
    additionalProperties: false
    properties:
      max_image_rms_px:
        type: number
        default: 1.0
        description: Images whose reprojection RMS exceeds max(this, 3 x median) are dropped.
      max_images:
        type: integer
        minimum: 3
        default: 40
        description: At most this many board images per view are used (evenly spaced).
      fix_k3:
        type: boolean
        default: true
        description: Keep the radial coefficient k3 at 0 (standard model; most lenses need only k1, k2).
      refine_intrinsics:
        type: boolean
        default: true
        description: Refine focal lengths, principal points and distortion in the joint bundle adjustment.
      distortion:
        type: string
        enum: [standard, rational]
        default: standard
        description: "Lens model: standard (k1 k2 p1 p2 k3) or rational (adds k4 k5 k6, OpenCV CALIB_RATIONAL_MODEL, for wide-angle lenses)."
  track2d:
    type: object
    default: {}
    additionalProperties: false
    properties:
      particles: {type: integer, minimum: 10, default: 500, description: "Particles per fish (500: identities are much less sensitive to the seed than with 200; see docs/benchmarks.md)."}
      seed: {type: integer, default: 0, description: Seed of the tracker's numpy Generator.}
      threshold: {type: number, exclusiveMinimum: 0, default: 25, description: "Foreground threshold, grey levels above or below the background."}
      polarity: {enum: [dark, bright, auto], default: auto, description: "Fish darker or brighter than the background."}
      min_area_px: {type: integer, minimum: 1, default: 15, description: Blobs smaller than this are noise.}
      background_frames: {type: integer, minimum: 3, default: 60, description: Frames sampled for the median background.}
      sigma_v_px: {type: number, exclusiveMinimum: 0, default: 3.885, description: "Std of the step length around its prediction, px (paper 4.1)."}
      sigma_theta1_deg: {type: number, exclusiveMinimum: 0, default: 1.478, description: "Narrow turning Gaussian, deg (paper 4.1)."}
      sigma_theta2_deg: {type: number, exclusiveMinimum: 0, default: 7.271, description: "Wide turning Gaussian, deg (paper 4.1)."}
      theta_mix: {type: number, minimum: 0, maximum: 1, default: 0.5, description: Weight of the narrow turning Gaussian.}
      turn_decay: {type: number, minimum: 0, maximum: 1, default: 0.5, description: "Attenuation constant d of eq. (6)."}
      motion_model: {enum: [hybrid, uniform], default: hybrid, description: "Particle motion model: hybrid = third-order step model and attenuated turning (paper eq. 3-7); uniform = constant velocity, the last step along the last head direction (the paper's Fig. 5 comparison)."}
      detection_size_px: {type: number, exclusiveMinimum: 0, default: 12.0, description: "External detections (detections/<view>.csv, one view): diameter of the disc that stands for a point without major/minor/angle, px."}
      detection_sigma_px: {type: number, exclusiveMinimum: 0, default: 1.0, description: "External detections: std of a detected point's position, px. An isolated fish's particles are weighed by this Gaussian point likelihood and its estimate is their posterior mean (not the noisy point itself), so the motion model sees smoothed steps. Synthetic 10 fish, points with 1 px noise, 3 seeds: IDF1 0.486 -> 0.601, switches 74 -> 40."}
      per_fish: {type: object, default: {}, description: "Motion parameters per fish id, overriding the five pooled keys (sigma_v_px, sigma_theta1_deg, sigma_theta2_deg, theta_mix, turn_decay) for that fish; zf3d fit-motion logs per-fish fits that can go here (fit_motion itself uses the pooled fit). Not with chunk_frames (each chunk numbers its fish afresh)."}
      fit_motion: {type: boolean, default: false, description: "Track twice: fit sigma_v, the turning sigmas and d to the first pass's confident segments (zf3d fit-motion, paper 4.1) and track again with them. Stitched IDF1, mean over 4 seeds, with the head / bend model (2026-12-12): FastTrack 0.865 -> 0.886 (reference gaps ignored 0.915 -> 0.944), synthetic 5 fish 0.998 -> 0.996; costs a second pass (docs/benchmarks.md)."}
      chunk_frames: {type: integer, minimum: 0, default: 0, description: "Track videos longer than this in overlapping chunks (memory bounded by the chunk; chunks run in parallel with workers > 1); 0 = one pass."}
      chunk_overlap: {type: integer, minimum: 1, default: 300, description: "Frames shared by consecutive chunks. A chunk's filter starts afresh and, once every fish has been alone in its blob for a while (100 observations), agrees exactly with the unchunked run; the chunks are then joined where they agree and the result equals one pass (the demo). A shoal that never separates within the overlap is joined at its best frame instead (logged as a warning); lengthen the overlap then."}
      workers: {type: integer, minimum: 1, default: 1, description: "Processes for chunked tracking; also the rule's threads."}
      detect_process: {type: boolean, default: true, description: "Read and detect a video's frames in a child process, a few frames ahead of the filter (the same tracks as in a thread, with less CPU per frame: docs/benchmarks.md); false: in a thread of the tracking process. Chunks tracked by several workers always use a thread."}
      chunk_jobs: {type: boolean, default: false, description: "Track each chunk of chunk_frames as its own Snakemake job (cluster jobs for one long recording), then join them; the same tracks as in one job. Not with fit_motion."}
      split_blobs: {type: boolean, default: false, description: "Split a blob of touching fish at higher contrast thresholds into one piece per dark body core (helps top views of fish that touch by their fins, e.g. FastTrack; hurts side views where fish lie across each other: see docs/benchmarks.md)."}
      stitch:
        type: object
        default: {}
        additionalProperties: false
        description: "Offline identity stitching across merges, with forward and backward motion (zf3d.stitch)."
        properties:
          enabled: {type: boolean, default: true}
          max_gap_frames: {type: integer, minimum: 1, default: 300, description: "Longest merge across which tracklets may be relinked, frames."}
          pf_bonus: {type: number, minimum: 0, default: 1.0, description: "Cost reduction of the particle filter's own link, nats (its decision stands unless the motion disagrees by more)."}
          max_group: {type: integer, minimum: 0, default: 3, description: "After a merge of more than this many fish the filter's identities stand (0: no limit). Synthetic 10 fish, 2 videos x 3 tracker seeds: IDF1 0.683 -> 0.765 with 3; 5 fish and FastTrack unchanged."}
  fuse3d:
    type: object
    default: {}
    additionalProperties: false
    properties:
      method: {enum: [auto, link, track3d], default: auto, description: "auto: track3d where every view has a video, link where some view has detections only. link: pair the views' 2D tracks, triangulate and link in 3D (zf3d.fuse3d). track3d: start from those linked tracks, then follow every fish with a 3D particle filter weighted by both views' foreground at once (zf3d.track3d; reads the videos, about 35-40 frames/s for 10 fish on two cores). Synthetic stereo, docs/benchmarks.md: 10 fish, 1800 frames, calibrated cameras, 3D IDF1 link 0.756, track3d 0.940 (with lost_cover 0.2: 0.885; without the contact check 0.835, without the backward run too 0.809), switches 33.0 and 3.7, RMSE 1.79 and 1.55 mm (3 runs); on the 5-fish demo track3d makes no switch."}
      track3d:
        type: object
        default: {}
        additionalProperties: false
        description: "method track3d: the 3D particle filter (zf3d.track3d.DEFAULTS)."
        properties:
          seed: {type: integer, default: 0, description: "Seed of the filter's numpy Generator."}
          particles: {type: integer, minimum: 10, default: 500, description: "Particles per fish (1000: RMSE 2.0 -> 1.8 mm on the 10-fish recording, at 15 instead of 26 frames/s)."}
          power: {type: number, exclusiveMinimum: 0, default: 8.0, description: "A particle's weight is its body's share on foreground (eq. 8) in each view, to this power."}
          sigma_a_mm: {type: number, exclusiveMinimum: 0, default: 0.5, description: "White-noise acceleration, mm per frame^2."}
          sigma_p_mm: {type: number, minimum: 0, default: 0.3, description: "Position noise, mm per frame."}
          sigma_heading_rad: {type: number, minimum: 0, default: 0.15, description: "Body direction random walk, rad per frame."}
          points: {type: integer, minimum: 8, default: 48, description: "Sample points per projected body ellipse."}
          lost_cover: {type: number, minimum: 0, maximum: 1, default: 0.3, description: "A fish whose body covers less foreground than this share in a view (or only other fish's in every view) is lost ... Synthetic stereo, 10 fish, 1800 frames, 9 runs: 3D IDF1 0.920 with 0.2, 0.958 with 0.3, 0.883 with 0.4 (5 runs); MOTA 0.965 -> 0.984 (docs/benchmarks.md)."}
          lost_frames: {type: integer, minimum: 1, default: 3, description: "... after this many frames in a row, and re-starts where foreground no other fish covers pairs across the views."}
          duplicate_mm: {type: number, minimum: 0, default: 2.0, description: "Of two fish this close, the one with less foreground is lost, mm."}
          gate_mm: {type: number, exclusiveMinimum: 0, default: 5.0, description: "A re-start pairs free foreground across the views within this ray distance, mm."}
          width_scale: {type: number, exclusiveMinimum: 0, default: 0.8, description: "The particles' body width / the width measured from the 2D blobs' PCA ellipses (edge blur widens those: synthetic fish 4.5-5.5 mm wide measure about 6). Synthetic stereo, 0.8 against 1.0: A/B sets IDF1 +0.02, switches 6.4 -> 3.6 (10 fish); 10-fish 1800-frame recording IDF1 0.827 -> 0.885, RMSE 1.95 -> 2.04 mm (docs/benchmarks.md)."}
          link_weight: {type: number, minimum: 0, default: 0.5, description: "The linked tracks' measured 3D positions (seen in two views, alone in its blob in one) as a second likelihood: a particle within link_sigma_mm of one weighs up to 1 + this more, before the power (0: the videos alone). Synthetic stereo, 10 fish, 1800 frames: RMSE 2.04 -> 1.63 mm, IDF1 0.885 -> 0.850 (three starts; A/B sets IDF1 +0.005 +- 0.06 paired, docs/benchmarks.md)."}
          link_sigma_mm: {type: number, exclusiveMinimum: 0, default: 3.0, description: "Reach of a linked position's pull, mm (Gaussian std). 6 mm with link_weight 0.2 cost identities (IDF1 0.777 on the long recording)."}
          burst_share: {type: number, minimum: 0, maximum: 1, default: 0.0, description: "Burst-and-coast: the share of particles kicked forward along the body each frame (0: off; 0.15 lowered RMSE by 0.2 mm on the synthetic A/B sets but cost 5-fish IDF1, docs/benchmarks.md)."}
          burst_mm: {type: number, minimum: 0, default: 1.5, description: "The kick: |N(0, this)| mm per frame^2."}
          backward: {type: boolean, default: true, description: "Run the filters a second time, backward in time from the last frame, and where the two runs disagree on who continues whom, let the body lengths measured before and after decide (zf3d.reconcile; the forward run stands where the lengths do not differ by 1 mm). The two runs go side by side on two cores: 29 instead of 41 frame pairs/s for 10 fish. Synthetic stereo, calibrated cameras, filter seeds 0-2: A/B sets 3D IDF1 5 fish 0.910 -> 0.966, 10 fish 0.913 -> 0.919 (30 paired runs, 10 better, none worse); 10 fish, 1800 frames, 0.809 -> 0.835 (3 starts, docs/benchmarks.md)."}
          contact_check: {type: boolean, default: true, description: "After tracking, check every contact of two fish (tracks within 10 mm): where the two left it with each other's body lengths (median over 4 s before and after, up to the pair's previous and next contact; by more than 1 mm in sum), exchange the tracks back there (zf3d.reconcile.check_contacts). Needs no second run and finds the exchanges the forward and backward runs share; 0.02 s on 1800 frames. Off where no view gives steady body lengths. Synthetic stereo, calibrated cameras, with the backward run and lost_cover 0.2: A/B sets 3D IDF1 5 fish 0.967 -> 0.981, 10 fish 0.920 -> 0.944 (30 paired runs, 6 better, 1 worse); 10 fish, 1800 frames, 0.835 -> 0.885 (3 starts, docs/benchmarks.md)."}
      gate_mm: {type: number, exclusiveMinimum: 0, default: 5.0, description: "Largest ray-to-ray distance of a cross-view pair (3D hypotheses and new tracks), mm."}
      link_gate_px: {type: number, exclusiveMinimum: 0, default: 30.0, description: "Largest distance between a track's projected prediction and a candidate, px."}
      isolated_continuity: {type: number, minimum: 0, default: 5.0, description: "Cost reduction (chi-square units of the innovation) per view for the 3D hypothesis that continues a track's 2D identity where the candidate is alone in its blob now and at the track's last frame (2D swaps happen in merges). Demo, 3 tracker seeds: 3D IDF1 0.774 -> 0.828 on average; 3 to 20 gave the same."}
      merged_continuity: {type: number, minimum: 0, default: 0.0, description: "The same for a fish merged in every view: the hypothesis that continues the 2D identity of the view with the smallest merge (two fish, now and at the last frame), whose 2D tracker had the fewest fish to keep apart. Off by default: 5 gave the demo (3 tracker seeds) 3D IDF1 0.905 / 0.851 / 0.956 -> 0.968 / 0.960 / 0.957, but the 10-fish stereo shoal 0.510 / 0.581 / 0.416 -> 0.522 / 0.527 / 0.363 (docs/benchmarks.md)."}
      relink: {type: boolean, default: true, description: "Offline, re-decide 3D identities across interactions with the motion before and after (zf3d.fuse3d.relink). Demo, 3 tracker seeds: 3D IDF1 0.828 -> 0.854."}
      continuity_bonus_px: {type: number, minimum: 0, default: 0.0, description: "Cost reduction for the candidate that continues a track's 2D identity, px (0: measured better on the demo over three tracker seeds, README)."}
      reproj_gate_px: {type: number, exclusiveMinimum: 0, default: 12.0, description: "Largest reprojection error of a pairing that starts a track, px."}
      pairing_gate: {type: number, minimum: 0, default: 3.0, description: "A 3D hypothesis whose candidates are all alone in their blobs is rejected when a view reprojects beyond this many times the recording's typical pairing residual (zf3d.fuse3d.pairing_sigma, at least sigma_isolated_px): the views see two fish (a ghost pairing). 0: off. Linked 2D tracks only. Synthetic stereo, 6 x 5 fish + 4 x 10 fish: 3D MOTA 0.924 -> 0.967 and 0.857 -> 0.882, IDF1 0.779 -> 0.833 and 0.688 -> 0.698 (docs/benchmarks.md)."}
      repair_px: {type: number, minimum: 0, default: 20.0, description: "Undo 2D identity swaps carried into 3D pairings (zf3d.fuse3d.repair_pairings): where two 3D tracks' candidates in one view come this close while apart in every other view, the candidates of that view are swapped back when the triangulation residual after the encounter says so, px (0: off). Linked 2D tracks only. Synthetic stereo, 10 fish, 1800 frames, tracker seeds 0-2, true cameras: 3D MOTA 0.908 / 0.890 / 0.827 -> 0.919 / 0.899 / 0.837; 4 x 10 fish A/B sets 0.887 -> 0.912 (docs/benchmarks.md)."}
      repair_margin: {type: number, minimum: 0, default: 10.0, description: "The swap must lower the summed triangulation residual (chi-square) of the two tracks by more than this."}
      innovation_gate: {type: number, exclusiveMinimum: 0, default: 25.0, description: Largest squared Mahalanobis distance between a measurement and the track's prediction.}
      single_view: {enum: [auto, true, false], default: auto, description: "Let one view alone update a track that no cross-view pairing fits (a ray measurement), from a candidate no other track explains: auto for views of detections (no 2D identities), true / false for every view."}
      max_speed_mm_s: {type: number, exclusiveMinimum: 0, default: 200.0, description: "Velocity prior of a new track, mm/s."}
      max_gap_frames: {type: integer, minimum: 0, default: 15, description: Frames without a measurement after which a track is lost and may restart elsewhere.}
      sigma_isolated_px: {type: number, exclusiveMinimum: 0, default: 1.0, description: "2D position uncertainty of a fish alone in its blob, px."}
      sigma_merged_px: {type: number, exclusiveMinimum: 0, default: 8.0, description: "2D position uncertainty of a fish sharing a blob, px."}
      share_penalty_px: {type: number, minimum: 0, default: 10.0, description: "Extra cost of a second track taking an unlinked detection (one detection standing for merged fish), px."}
      shadow_mm: {type: number, minimum: 0, default: 10.0, description: "A track left without a measurement this close to a measured one is a shadow and re-starts on a pairing nobody explains; with unlinked detections also the distance below which fish are interacting for relink, mm (0: off)."}
      appearance: {type: boolean, default: true, description: "relink: the fish's body length (mm, from the view where it is steadiest, e.g. the top view) joins the motion in the link costs across interactions."}
      smoother:
        type: object
        default: {}
        additionalProperties: false
        properties:
          enabled: {type: boolean, default: true}
          measurement_sigma_mm: {type: number, exclusiveMinimum: 0, default: 1.0, description: "Used where a point has no covariance, mm."}
          accel_sigma_mm_s2: {type: number, exclusiveMinimum: 0, default: 3000.0, description: "White-noise acceleration, mm/s^2 (with fit_noise: the fit's starting value; link3d's motion gate always uses it)."}
          shared_scale: {type: number, minimum: 1, default: 16.0, description: "Factor on the covariance of a measurement whose detection stood for several fish (external detections without 2D identities): the blob centre is off each fish by about half their distance for the whole merge. 16 = 4 x sigma_merged_px."}
          joint: {type: boolean, default: true, description: "Fish that share a detection in one view (external detections merged into one) and have their own in another are smoothed together: the shared detection's ray passes through the mean of their positions (sigma_merged_px across it), each own detection's ray through its fish, and the motion spreads them around the blob's centre. Rows shared in every view keep their triangulated point (x shared_scale). Batch smoothing only (fixed_lag_s 0)."}
          fit_noise: {type: boolean, default: true, description: "Fit the white-noise acceleration and a measurement-covariance scale (>= 1) to the recording's own 3D measurements (maximum likelihood of a constant-velocity Kalman filter); the values go to tracks3d.meta.yaml."}
          robust: {enum: [huber, cauchy, none], default: huber}
          robust_k: {type: number, exclusiveMinimum: 0, default: 1.345}
          fixed_lag_s: {type: number, minimum: 0, default: 0.0, description: "0: smooth each track at once (offline). > 0: GTSAM's BatchFixedLagSmoother with this lag, s; each frame is final once the lag has passed (online / streaming use)."}
  planar:
    type: object
    default: {}
    additionalProperties: false
    properties:
      z_mm: {type: number, default: 0.0, description: "Monocular experiments with a world frame: height of the swimming plane (world z), mm; 0 = the plane of the board or references."}
  export:
    type: object
    default: {}
    additionalProperties: false
    properties:
      figure_dpi: {type: integer, minimum: 50, default: 110}
  overlay:
    type: object
    default: {}
    additionalProperties: false
    properties:
      enabled: {type: boolean, default: false, description: "Also draw the 2D tracks on each view's video: OUT/overlay/<view>.mp4 and a still <view>.png."}
      trail: {type: integer, minimum: 0, default: 30, description: "Trail length, frames."}
      scale: {type: number, exclusiveMinimum: 0, maximum: 4, default: 1.0, description: "Output size / video size."}
  evaluate:
    type: object
    default: {}
    additionalProperties: false
    properties:
      threshold_mm: {type: number, exclusiveMinimum: 0, default: 10.0, description: "3D matching distance, mm."}
      threshold_px: {type: number, exclusiveMinimum: 0, default: 5.0, description: "2D matching distance, px."}
