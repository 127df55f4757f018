# The active tracks after one frame. header.stamp is the acquisition stamp of that frame;
# header.frame_id the camera optical frame of the positions.
std_msgs/Header header
uint64 frame_index      # frames processed by the tracker, counting from 0
Track[] tracks
