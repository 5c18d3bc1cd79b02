# Study: the authors' heading input channel, here as (cos, sin) turned with the rotation
# augmentation (theirs feeds the raw angle, which the rotation leaves unchanged).
run:
  name: study_authors_heading
model:
  net:
    init_args:
      heading_input: true
