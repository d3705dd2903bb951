agents:
- start: [42, 37, 1.57]
  name: agent0
  goal: [27, 40, -1.57]
- start: [23, 39, 0.0]
  name: agent1
  goal: [16, 7, -1.57]
- start: [47, 8, -1.57]
  name: agent2
  goal: [20, 44, 0.0]
- start: [25, 14, 0.0]
  name: agent3
  goal: [37, 4, -1.57]
- start: [48, 37, 1.57]
  name: agent4
  goal: [6, 36, -1.57]
map:
  dimensions: [50, 50]
  obstacles:
  - [24, 26]
  - [38, 48]
  - [1, 7]
  - [41, 48]
  - [12, 15]
  - [44, 21]
  - [13, 42]
  - [13, 20]
  - [32, 28]
  - [4, 1]
