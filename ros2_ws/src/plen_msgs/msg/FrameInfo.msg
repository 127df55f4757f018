# Metadata of one raw frame, published beside sensor_msgs/Image with the same header.
std_msgs/Header header
uint64 frame_id_camera      # frame counter of the source (camera block id, file index, bag message index)
uint64 frames_lost          # frames the source knows it lost before this one
float64 exposure_s          # s, exposure time; 0 when unknown
string source               # e.g. "sim", "replay:/path/to/bag", "camera:SERIAL"
