cd /work/main
for v in joint me1; do
  extra=""; [ $v = me1 ] && extra="--set model_epochs=1"
  /usr/bin/time -f "%e s wall" .venv/bin/python -m experiments.sweep --tasks inverted_double_pendulum --methods bi \
    --etas 0.1,0.3 --sigmas 1 --seeds 2 --steps 327680 --set share_first_layer=false --set seed=2 $extra --out /tmp/idp/${v}_s2 > /tmp/idp/${v}_s2.log 2>&1
done
echo done > /tmp/idp/finished2
