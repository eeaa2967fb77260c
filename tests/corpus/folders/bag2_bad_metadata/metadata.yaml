rosbag2_bagfile_information: [this is not, a bag
