# One particle track as the live tracker sees it at the stamp of its TrackArray.
# Positions in the camera optical frame of the TrackArray header (REP 103: z forward, x right, y down).

uint8 STATE_TENTATIVE=0   # started from the two-frame initialisation, fewer than 4 frames
uint8 STATE_PREDICTED=1   # 4 or more frames, continued by polynomial prediction
uint8 STATE_COASTING=2    # no particle matched in the latest frame; kept while a gap of up to 3 frames may be bridged
uint8 STATE_ENDED=3       # finished in this frame; will not be continued

uint64 id                               # track id, unique within one tracker run
geometry_msgs/Point position            # m, latest position (measured, or predicted while coasting)
geometry_msgs/Vector3 velocity          # m/s, from the rolling polynomial fit at the latest frame
geometry_msgs/Vector3 acceleration      # m/s^2, from the rolling polynomial fit at the latest frame
uint32 n_frames                         # frames with a measured position on this track so far
int64 first_stamp_ns                    # ns, acquisition stamp of the track's first frame
uint8 state                             # one of the STATE_ constants
