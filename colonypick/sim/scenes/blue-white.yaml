# A blue/white screening plate (docs/architecture.md, Selection): colonies as an X-gal plate shows
# them, blue (lacZ intact) and white (the insert broke lacZ: the ones a lab picks), each with its
# `colour` (the truth `colonypick demo --scene blue-white --select 'colour == "white"'` is scored
# against). 16 well-isolated colonies and two touching or merged groups, on the reference arm's
# layout (as default.yaml).
# Made with: colonypick.sim.scene.blue_white_scene(3) (then saved with save_scene).
name: blue-white
plate:
  center_m: [0.18, 0.0]
  agar_z_m: 0.01
  yaw_rad: 0.0
  dish_radius_m: 0.0435
  wall_m: 0.002
  lid_offset_m: [0.0004, -0.0003]
  agar:
    kind: lab
    color: [0.78, 0.68, 0.45]
    opacity: 0.92
    mottle: 0.02
    grain: 0.008
    rim_width_m: 0.0015
    rim_clearing: 0.0
  marker: 1
  condensation: 0.0
  light_dir_rad: 0.8
  seed: 1742692731
colonies:
- id: 1
  x_m: 0.16053713696278157
  y_m: 0.022279246702013047
  radius_m: 0.001528586701007156
  shape: round
  irregularity: 0.0
  shape_seed: 202139719
  color: [0.9391246303963333, 0.9182729211402292, 0.8640046378459159]
  opacity: 0.953783778729216
  dome: 0.7825069019344395
  gloss: 0.31368046549951656
  center_color: null
  colour: white
- id: 2
  x_m: 0.16034651215148227
  y_m: 0.01983997059174201
  radius_m: 0.0016775596456615014
  shape: round
  irregularity: 0.0
  shape_seed: 687170219
  color: [0.9518972457726778, 0.9426456385620651, 0.8728690482421365]
  opacity: 0.9773460274766412
  dome: 0.5193604892067503
  gloss: 0.3255944008137347
  center_color: null
  colour: white
- id: 3
  x_m: 0.20896703365941938
  y_m: 0.00629779940493265
  radius_m: 0.001199535785006418
  shape: round
  irregularity: 0.0
  shape_seed: 532409422
  color: [0.2932384710287637, 0.43867601577264376, 0.7077777883899136]
  opacity: 0.9629886874274312
  dome: 0.6630608843492973
  gloss: 0.4731195631441401
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 4
  x_m: 0.21060757141338743
  y_m: 0.0076904586262677805
  radius_m: 0.0013893559352089256
  shape: round
  irregularity: 0.0
  shape_seed: 640300361
  color: [0.9492292985931959, 0.9154158948393847, 0.8429826870056446]
  opacity: 0.9678480184666254
  dome: 0.4409279687688298
  gloss: 0.5399073349864615
  center_color: null
  colour: white
- id: 5
  x_m: 0.20664265367264695
  y_m: 0.007167375129778539
  radius_m: 0.0016969228350024632
  shape: round
  irregularity: 0.0
  shape_seed: 1409593900
  color: [0.27222472454911856, 0.4473441973774024, 0.726387385009158]
  opacity: 0.9091978615987851
  dome: 0.7484556599174357
  gloss: 0.31014975077923085
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 6
  x_m: 0.17257957755259698
  y_m: 0.008349656926185375
  radius_m: 0.0020988955499694237
  shape: round
  irregularity: 0.0
  shape_seed: 845952504
  color: [0.2833056880404579, 0.4385906095134474, 0.7297203688325468]
  opacity: 0.9552223418369277
  dome: 0.6267911497811649
  gloss: 0.5684318709131719
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 7
  x_m: 0.17033372233568234
  y_m: -0.030697031598363633
  radius_m: 0.002463867961741687
  shape: irregular
  irregularity: 0.05270468789354826
  shape_seed: 576299528
  color: [0.9219560415073743, 0.9236497633528263, 0.87520845199697]
  opacity: 0.909675776838945
  dome: 0.597138791569733
  gloss: 0.5397841644758148
  center_color: null
  colour: white
- id: 8
  x_m: 0.19539230579232153
  y_m: -0.021172830123110963
  radius_m: 0.0027443702733398008
  shape: round
  irregularity: 0.0
  shape_seed: 415597316
  color: [0.3094506292609481, 0.44642911792323126, 0.6923259018607079]
  opacity: 0.9479884167224071
  dome: 0.5473127340556325
  gloss: 0.4358801147116833
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 9
  x_m: 0.18170453090013708
  y_m: 0.004047833130793349
  radius_m: 0.002271253249826664
  shape: lobed
  irregularity: 0.26691274961459355
  shape_seed: 1464347876
  color: [0.29736033353626146, 0.4511519979673213, 0.7431345616649344]
  opacity: 0.9336244925569811
  dome: 0.7096419265241274
  gloss: 0.35746591719767434
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 10
  x_m: 0.18205210756113854
  y_m: -0.021798057183315997
  radius_m: 0.0012313606696825752
  shape: round
  irregularity: 0.0
  shape_seed: 425523269
  color: [0.30414500716817405, 0.45907646230711724, 0.7161514663968962]
  opacity: 0.9709454579769297
  dome: 0.5571881775820836
  gloss: 0.3395406308606227
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 11
  x_m: 0.14992395144216705
  y_m: 0.0034569708175856
  radius_m: 0.0017568315765732097
  shape: irregular
  irregularity: 0.0740382785151291
  shape_seed: 153275335
  color: [0.288939404304666, 0.46150449727278164, 0.7275682904107889]
  opacity: 0.9642115387098914
  dome: 0.6976025374449925
  gloss: 0.5252654956778243
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 12
  x_m: 0.16179019665265235
  y_m: -0.0013338326604191084
  radius_m: 0.002512222466603131
  shape: round
  irregularity: 0.0
  shape_seed: 1978750406
  color: [0.9672904297751723, 0.9327649722111566, 0.8398967242122534]
  opacity: 0.9117885922840924
  dome: 0.6474626183090609
  gloss: 0.4329666121087028
  center_color: null
  colour: white
- id: 13
  x_m: 0.17574178533279422
  y_m: -0.008145232069162754
  radius_m: 0.001367038359011154
  shape: round
  irregularity: 0.0
  shape_seed: 677959338
  color: [0.29790771482397377, 0.4300679726309238, 0.7277322726874874]
  opacity: 0.9204593728847815
  dome: 0.6661386720726878
  gloss: 0.33314267510234014
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 14
  x_m: 0.16106114568123842
  y_m: -0.026099594465312296
  radius_m: 0.0015155500293519935
  shape: lobed
  irregularity: 0.2931845423264195
  shape_seed: 1517524496
  color: [0.9441148609589335, 0.9388484387484568, 0.8271125491241144]
  opacity: 0.9336316451063914
  dome: 0.7747735382670797
  gloss: 0.25040754060604425
  center_color: null
  colour: white
- id: 15
  x_m: 0.1477763112858727
  y_m: -0.006233842726173507
  radius_m: 0.0020612611082570865
  shape: irregular
  irregularity: 0.05044832366252179
  shape_seed: 1967408486
  color: [0.9436321974030052, 0.933737453631427, 0.8500233907459811]
  opacity: 0.9065155190168029
  dome: 0.6815556432108748
  gloss: 0.3233027022859358
  center_color: null
  colour: white
- id: 16
  x_m: 0.1996196973333712
  y_m: -0.0003549667591011482
  radius_m: 0.0017950095187351826
  shape: round
  irregularity: 0.0
  shape_seed: 1819571419
  color: [0.28421365370208956, 0.448240602691861, 0.7301252989568253]
  opacity: 0.9243697824198727
  dome: 0.7491060250531897
  gloss: 0.42596713801339003
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 17
  x_m: 0.19376586358950373
  y_m: 0.004509370748811088
  radius_m: 0.0024304802467063407
  shape: round
  irregularity: 0.0
  shape_seed: 992109352
  color: [0.9187943148612616, 0.9255393573433232, 0.854269728027808]
  opacity: 0.936246846941706
  dome: 0.6665507699841169
  gloss: 0.3295648782016616
  center_color: null
  colour: white
- id: 18
  x_m: 0.1885048652816782
  y_m: 0.021143103036321387
  radius_m: 0.002271096329953812
  shape: round
  irregularity: 0.0
  shape_seed: 1425377302
  color: [0.3091761414866886, 0.4620694738010655, 0.7115374864774524]
  opacity: 0.9657688293437472
  dome: 0.6560075964896859
  gloss: 0.45738898165441055
  center_color: [0.18, 0.3, 0.58]
  colour: blue
- id: 19
  x_m: 0.17268822332177375
  y_m: -0.016981817793895054
  radius_m: 0.001384604020310418
  shape: lobed
  irregularity: 0.2894021856607214
  shape_seed: 602728203
  color: [0.9585504379995875, 0.923561810691914, 0.8389528342565088]
  opacity: 0.9460050747548238
  dome: 0.6883088678218532
  gloss: 0.20490502710835706
  center_color: null
  colour: white
- id: 20
  x_m: 0.1892340439772307
  y_m: 0.02902924471553983
  radius_m: 0.0014154882684574528
  shape: round
  irregularity: 0.0
  shape_seed: 820799735
  color: [0.9364365124069198, 0.9348792007677402, 0.8524223914031248]
  opacity: 0.9538102595904442
  dome: 0.5804711306717265
  gloss: 0.4554474306431957
  center_color: null
  colour: white
- id: 21
  x_m: 0.17514904422529196
  y_m: 0.0312410160610144
  radius_m: 0.0017382897341789358
  shape: round
  irregularity: 0.0
  shape_seed: 1991111194
  color: [0.9577912000179489, 0.9281277135505628, 0.8504897567267368]
  opacity: 0.9036467010771336
  dome: 0.5064392189501356
  gloss: 0.2793488820477502
  center_color: null
  colour: white
destination:
  kind: dish
  center_m: [0.09, 0.1559]
  z_m: 0.01
  pitch_m: 0.009
  radius_m: 0.036
  yaw_rad: 0.0
camera:
  width: 640
  height: 480
  vfov_rad: 0.7853981633974483
  dist: [-0.08, 0.01, 0.0, 0.0, 0.0]
  bench_color: [0.12, 0.12, 0.13]
  noise_sigma: 0.01
  blur_sigma_px: 0.5
  px_per_m: 9000.0
