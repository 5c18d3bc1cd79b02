# Study (beyond the paper): the rotation augmentation by 90, 180 or 270 degrees only, so a
# training scene's roads stay on the map's grid (ApolloScape's recordings are in a city's
# map frame), instead of any angle.
run:
  name: study_rotate_quarter
data:
  rotation: quarter
