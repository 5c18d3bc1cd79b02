# Study (beyond the paper): ETH/UCY pedestrians as extra training scenes. The 8 ETH/UCY files,
# resampled from 0.4 s to ApolloScape's 0.5 s and cut into 6 + 6-step windows every 2 steps
# (2516 scenes, all pedestrians: the class with 58 % of the WSADE weight), join ApolloScape's
# training scenes; validation and test stay on ApolloScape. Prepare them first:
#   grip prepare table --name eth_ucy_2hz --raw ../shared/data/eth_ucy/*.txt --frame 0 \
#     --agent 1 --x 2 --y 3 --units m --dt 0.4 --resample_dt 0.5 --history 6 --future 6 \
#     --split time --val_frac 0 --test_frac 0 --stride 2 --default_type 3 --out data/processed
run:
  name: study_extra_eth_ucy
data:
  extra_train: [data/processed/eth_ucy_2hz]
